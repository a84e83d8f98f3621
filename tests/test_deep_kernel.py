import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxus import deep_kernel, space


def test_paper_architecture():
    params = deep_kernel.init(jax.random.PRNGKey(0))
    shapes = [params[k]["kernel"].shape for k in sorted(params, key=lambda s: int(s[-1]))]
    assert shapes == [(6, 400), (400, 300), (300, 1)]
    out = deep_kernel.features(params)(jnp.zeros((5, 6)))
    assert out.shape == (5, 1)


def test_train_save_load_roundtrip(tmp_path):
    key = jax.random.PRNGKey(0)
    poses = space.uniform(key, 120)
    q = jnp.clip(1.0 - jnp.sum(jnp.square(space.to_unit(poses) - 0.5), axis=1), 0.0, 1.0)
    cfg = deep_kernel.TrainConfig(hidden=(16, 8), max_epochs=60, patience=10)
    res = deep_kernel.train(key, poses, q, cfg)
    assert res.train_loss.shape == (60,) and res.val_loss.shape == (60,)
    assert res.val_loss.min() < res.val_loss[0]
    # same key, same result
    again = deep_kernel.train(key, poses, q, cfg)
    np.testing.assert_array_equal(res.val_loss, again.val_loss)
    path = tmp_path / "dk.msgpack"
    deep_kernel.save(path, res.params, {"note": "test"})
    loaded = deep_kernel.load(path)
    u = space.to_unit(poses[:7])
    np.testing.assert_array_equal(deep_kernel.apply(loaded, u), deep_kernel.apply(res.params, u))


def test_bad_inputs_and_files(tmp_path):
    with pytest.raises(ValueError, match="poses must be"):
        deep_kernel.train(jax.random.PRNGKey(0), jnp.zeros((5, 3)), jnp.zeros(5))
    path = tmp_path / "dk.msgpack"
    deep_kernel.save(path, deep_kernel.init(jax.random.PRNGKey(0), (4,)))
    path.write_bytes(b"not msgpack")
    with pytest.raises(ValueError, match="dk.msgpack"):
        deep_kernel.load(path)
