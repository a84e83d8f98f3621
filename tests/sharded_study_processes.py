"""One of two processes running ``jaxus.study.pipeline.run_study`` together (tests/test_sharding.py
starts both): ``jax.distributed.initialize`` on localhost, 2 simulated CPU devices each, stage
functions replaced by cheap ones that leave a marker naming the process that ran them; the "bo"
stand-in computes a small sharded study over all 4 devices. The study runs twice (the second time
every stage is cached). Usage: python sharded_study_processes.py PROCESS_ID PORT OUT
"""

from __future__ import annotations

import json
import os
import sys

os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=2"
os.environ["JAX_PLATFORMS"] = "cpu"

import jax  # noqa: E402
import numpy as np  # noqa: E402

from jaxus import objectives, sharding, space  # noqa: E402

# jaxus.study is imported in main(), after jax.distributed.initialize: importing it starts the
# backend (jaxus.phantom builds arrays at import), as `jaxus study --distributed` does
STAGE_NAMES = ("dataset", "iqe", "dkdata", "dk", "bo", "report")


def _mark(d, name="ran"):
    (d / f"{name}-by-{jax.process_index()}").write_text("")


def plain_stage(config, d, inputs, log):
    _mark(d)
    if jax.process_index() == 0:
        (d / "out.txt").write_text(d.name)  # what the next stage reads
    for u in inputs.values():  # upstream outputs must be there for every process
        assert (u / "DONE").is_file() and (u / "out.txt").is_file(), u


def bo_stage(config, d, inputs, log):
    _mark(d)
    for u in inputs.values():
        assert (u / "DONE").is_file(), u
    keys = np.asarray(jax.random.split(jax.random.PRNGKey(config.seed), config.runs))
    mesh = sharding.run_mesh()
    placed, runs = sharding.prepare((keys,), (0,), mesh)
    fn = sharding.shard_runs(
        lambda k: jax.vmap(lambda k: jax.vmap(objectives.hartmann6_quality)(
            space.uniform(k, 4)))(k), mesh, (0,), 0)
    y = sharding.cut_runs(sharding.to_host(fn(*placed)), 0, runs)
    if jax.process_index() == 0:
        np.save(d / "result.npy", y)
        (d / "out.txt").write_text(d.name)


def report_stage(config, d, inputs, log):
    _mark(d)
    if jax.process_index() == 0:
        (d / "report.md").write_text("report")


STAGES = {s: plain_stage for s in STAGE_NAMES} | {"bo": bo_stage, "report": report_stage}


def main(process_id: int, port: int, out: str) -> None:
    jax.distributed.initialize(coordinator_address=f"localhost:{port}", num_processes=2,
                               process_id=process_id)
    from jaxus.study import pipeline, preset

    assert pipeline.STAGES == STAGE_NAMES, pipeline.STAGES
    config = preset("quick", runs=6, seed=4)
    first = pipeline.run_study(out, config, stages=STAGES, log=lambda *a: None)
    second = pipeline.run_study(out, config, stages=STAGES, log=lambda *a: None)
    with open(os.path.join(out, f"process{process_id}.json"), "w") as f:
        json.dump({"first": {s: r["cached"] for s, r in first.items()},
                   "second": {s: r["cached"] for s, r in second.items()}}, f)
    jax.distributed.shutdown()


if __name__ == "__main__":
    main(int(sys.argv[1]), int(sys.argv[2]), sys.argv[3])
