"""One of two processes of a CPU "cluster" on this machine (tests/test_sharding.py starts both):
``jax.distributed.initialize`` on localhost, 2 simulated CPU devices per process, a 4-device
"runs" mesh across both, and a small study of independent runs (Hartmann-6 at 8 uniform poses per
run). Writes ``OUT/process<i>.json``. Usage: python sharded_two_processes.py PROCESS_ID PORT OUT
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

R = 6  # padded to 8 over the 4 devices of both processes


def study(keys, scale):
    """keys (R, 2) -> (R, 8): the quality of 8 uniform poses per run, times ``scale``."""
    return jax.vmap(lambda k: jax.vmap(objectives.hartmann6_quality)(space.uniform(k, 8)))(
        keys) * scale


def main(process_id: int, port: int, out: str) -> None:
    jax.distributed.initialize(coordinator_address=f"localhost:{port}", num_processes=2,
                               process_id=process_id)
    keys = np.asarray(jax.random.split(jax.random.PRNGKey(11), R))  # the same in both processes
    mesh = sharding.run_mesh()
    placed, runs = sharding.prepare((keys, np.float32(2.0)), (0, None), mesh)
    y = sharding.shard_runs(study, mesh, (0, None), out_axis=0)(*placed)
    full = sharding.cut_runs(sharding.to_host(y), 0, runs)
    with open(os.path.join(out, f"process{process_id}.json"), "w") as f:
        json.dump({"process_index": jax.process_index(), "process_count": jax.process_count(),
                   "global_devices": len(jax.devices()), "local_devices": len(jax.local_devices()),
                   "fully_addressable": bool(y.is_fully_addressable),
                   "local_shard_rows": [[s.index[0].start, s.index[0].stop]
                                        for s in y.addressable_shards],
                   "result": full.tolist()}, f)
    jax.distributed.shutdown()


if __name__ == "__main__":
    main(int(sys.argv[1]), int(sys.argv[2]), sys.argv[3])
