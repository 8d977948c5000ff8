"""The device-resident training split (posa_jax.data.resident) against the host loader
(posa_jax.data.windows.WindowLoader) over real TFDS files (the ``written`` fixture,
``conftest.py``): the same windows for the same seed and epoch, in every action mode; the same
position semantics; the choice between the two."""

import json

import jax
import numpy as np
import pytest

from posa_jax import actions as actions_lib
from posa_jax.augment import augment_batch
from posa_jax.data import rlds, resident, windows
from posa_jax.tokenizer import ByteTokenizer

TOKENIZER = ByteTokenizer(context_length=48)
MODES = {"joint": dict(), "relative": dict(relative=True),
         "per_step": dict(relative=True, chunk_steps=True), "ee": dict(action_mode="ee")}


def loaders(written, mode="joint", batch_size=8, seed=5, block_episodes=2):
    ds = rlds.load_dataset(written[0])
    host = windows.WindowLoader(ds, TOKENIZER, ds.stats, batch_size, seed=seed,
                                block_episodes=block_episodes, prefetch=0, **MODES[mode])
    packed = resident.pack(ds, TOKENIZER, ds.stats, host.codec)
    dev = resident.ResidentLoader(packed, batch_size, seed=seed, block_episodes=block_episodes)
    assert dev.chunk == 30
    return host, dev, packed


def take(iterator, n):
    return [jax.device_get(next(iterator)) for _ in range(n)]


def assert_same(host_batches, dev_batches):
    for h, d in zip(host_batches, dev_batches, strict=True):
        assert h.keys() == d.keys()
        for k in h:
            assert h[k].dtype == d[k].dtype and h[k].shape == d[k].shape, k
            np.testing.assert_array_equal(d[k], h[k], err_msg=k)  # bit for bit


@pytest.mark.parametrize("mode", sorted(MODES))
def test_device_batches_equal_the_host_loaders(written, mode):
    host, dev, _ = loaders(written, mode)
    n = len(host)
    assert len(dev) == n and dev.num_windows == host.num_windows
    assert_same(take(iter(host), n + 3), take(iter(dev), n + 3))  # across an epoch boundary
    assert dev.state_dict() == host.state_dict()
    host.close()


def test_device_loader_resumes_from_either_loaders_position(written):
    host, dev, _ = loaders(written, "relative", block_episodes=None)
    n = len(host)
    want = take(iter(host), n + 4)
    for stop in (2, n - 1, n + 1):
        src = loaders(written, "relative", block_episodes=None)[0]
        it = iter(src)
        take(it, stop)
        state = json.loads(json.dumps(it.state_dict()))  # as a checkpoint keeps it
        _, resumed, _ = loaders(written, "relative", block_episodes=None)
        resumed.load_state_dict(state)
        assert_same(want[stop:stop + 2], take(iter(resumed), 2))
        back = loaders(written, "relative", block_episodes=None)[0]
        back.load_state_dict(json.loads(json.dumps(resumed.state_dict())))
        assert_same(want[stop + 2:stop + 3], take(iter(back), 1))
        src.close()
    with pytest.raises(ValueError, match="batch_size=8 but this loader has 4"):
        loaders(written, batch_size=4)[1].load_state_dict(state)
    other = take(iter(loaders(written, "relative", seed=6, block_episodes=None)[1]), 1)
    assert not np.array_equal(other[0]["ee_pos"], want[0]["ee_pos"])


def test_take_stacks_the_iterators_next_batches(written):
    """``take(n)`` (several train steps per dispatch): the next n batches of the iterator,
    stacked [n, B, ...], across an epoch boundary, with the position moved past them; the
    iterator goes on from there."""
    host, dev, _ = loaders(written)
    n = len(host)
    want = take(iter(host), n + 3)
    it = iter(dev)
    first = take(it, n - 2)
    stacked = jax.device_get(dev.take(3))                 # the last 2 of epoch 0, 1 of epoch 1
    assert (dev.state_dict()["epoch"], dev.state_dict()["index"]) == (1, dev.batch_size)
    rows = [{k: v[i] for k, v in stacked.items()} for i in range(3)]
    assert_same(want[:n + 2], first + rows + take(it, 1))
    host.close()


def test_augmentation_on_device_batches_is_deterministic_per_seed(written):
    _, dev, _ = loaders(written)
    batch = next(iter(dev))
    shift = jax.jit(augment_batch, static_argnums=2)
    a = shift(batch, jax.random.key(1), 3)
    b = shift(batch, jax.random.key(1), 3)
    c = shift(batch, jax.random.key(2), 3)
    for k in ("images", "cam_K"):
        np.testing.assert_array_equal(a[k], b[k])
    assert not np.array_equal(a["images"], c["images"])
    np.testing.assert_array_equal(a["state"], batch["state"])


def test_choose_loader():
    gb = 10 ** 9
    assert resident.choose_loader("host", 5 * gb, 10 * gb)[0] == "host"
    kind, why = resident.choose_loader("auto", 5 * gb, 10 * gb)
    assert kind == "device" and "fits" in why
    kind, why = resident.choose_loader("auto", 12 * gb, 10 * gb)
    assert kind == "host" and "needs 12.00 GB, over the device budget of 10.00 GB" in why
    kind, why = resident.choose_loader("auto", 1, 0)
    assert kind == "host" and "CPU backend" in why
    assert resident.choose_loader("device", 12 * gb, 0)[0] == "device"
    with pytest.raises(ValueError, match="needs 12.00 GB, over the device budget.*'host'"):
        resident.choose_loader("device", 12 * gb, 10 * gb)
    kind, why = resident.choose_loader("auto", 1, 10 * gb, processes=2)
    assert kind == "host" and "2 processes" in why
    with pytest.raises(ValueError, match="serves one process"):
        resident.choose_loader("device", 1, 10 * gb, processes=2)
    with pytest.raises(ValueError, match="config.data.loader='gpu'; valid: auto, host, device"):
        resident.choose_loader("gpu", 1, 10 * gb)
    assert resident.device_budget(2.5) == 2.5e9
    assert resident.device_budget(0.0) == 0  # the tests run on the CPU backend


def test_estimate_matches_the_packed_split(written):
    ds = rlds.load_dataset(written[0])
    codec = actions_lib.Codec("ee", ds.stats, 30)
    packed = resident.pack(ds, TOKENIZER, ds.stats, codec)
    per_episode = sum(packed.arrays[k].nbytes
                      for k in ("tokens", "grasp_pose", "start", "length"))
    size = packed.arrays["images"].shape[2]
    assert packed.nbytes - per_episode == resident.estimate_bytes(
        ds.episode_lengths, size, 2, 17, 5, 30)
