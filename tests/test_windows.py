"""Training windows and the resumable loader (posa_jax.data.windows) over real TFDS files: the
synthetic dataset of the ``episodes`` / ``written`` fixtures (``conftest.py``)."""

import json

import numpy as np
import pytest

from posa_jax.data import rlds, stats as stats_lib, windows
from posa_jax.tokenizer import ByteTokenizer
from tests.synthetic import RLDS_SIZE as H, source_index

W = H


def test_next_event_index_hand_made():
    g = np.array([0, 0, 1, 1, 1, 0, 0], bool)
    np.testing.assert_array_equal(windows.next_event_index(g), [2, 2, 2, 5, 5, 5, -1])
    np.testing.assert_array_equal(windows.next_event_index(np.ones(4, bool)), [-1] * 4)
    np.testing.assert_array_equal(windows.next_event_index(np.array([1, 0, 1], bool)), [1, 1, 2])


def test_next_event_agrees_with_anchors():
    anchors = pytest.importorskip("posa_jax.anchors")
    rng = np.random.default_rng(0)
    g = rng.random((6, 25)) < 0.3
    g[0] = False
    ee = rng.normal(size=(6, 25, 3)).astype(np.float32)
    for row, pos in zip(g, ee):
        ours = windows.next_event_index(row)
        idx, valid = (np.asarray(a) for a in anchors.next_event_index(anchors.gripper_events(row)))
        np.testing.assert_array_equal(ours >= 0, valid)
        np.testing.assert_array_equal(ours[valid], idx[valid])
        points, _ = anchors.next_event_points(pos, row)
        np.testing.assert_array_equal(np.asarray(points)[valid], pos[ours[valid]])


def test_windows_at_episode_end(written, episodes):
    data_dir, path = written
    ds = rlds.load_dataset(data_dir)
    stats = ds.stats
    want = episodes[source_index(path)["train"][0]]
    prep = windows.prepare_episode(ds[0], stats, ByteTokenizer(context_length=48))
    length = len(want["action"])
    norm = stats_lib.normalize(want["action"], stats, "action")
    last = windows.window_at(prep, length - 1)
    assert last["action_mask"].tolist() == [True] + [False] * 29
    np.testing.assert_array_equal(last["actions"], np.repeat(norm[-1:], 30, axis=0))
    near = windows.window_at(prep, length - 5)
    assert near["action_mask"].sum() == 5 and near["action_mask"][:5].all()
    np.testing.assert_array_equal(near["actions"][:5], norm[-5:])
    np.testing.assert_array_equal(near["actions"][5:], np.repeat(norm[-1:], 25, axis=0))
    mid = windows.window_at(prep, 3)
    assert mid["action_mask"].all()
    np.testing.assert_array_equal(mid["actions"], norm[3:33])
    np.testing.assert_array_equal(mid["images"][0], want["head_image"][3])
    np.testing.assert_array_equal(mid["images"][1], want["wrist_image"][3])
    want_state = stats_lib.normalize(want["state"][3], stats, "state")
    np.testing.assert_array_equal(mid["state"], want_state)
    np.testing.assert_array_equal(mid["ee_pos"], want["ee_pos"][3])
    want_tokens = ByteTokenizer(48)([want["language_instruction"]])[0]
    np.testing.assert_array_equal(mid["tokens"], want_tokens)
    close, release = length // 3, 2 * length // 3  # the synthetic gripper events
    np.testing.assert_array_equal(mid["task_point"], want["ee_pos"][close])
    at_event = windows.window_at(prep, close)
    np.testing.assert_array_equal(at_event["task_point"], want["ee_pos"][close])
    after = windows.window_at(prep, close + 1)
    np.testing.assert_array_equal(after["task_point"], want["ee_pos"][release])
    assert bool(after["task_valid"]) and not bool(last["task_valid"])
    np.testing.assert_array_equal(last["task_point"], np.zeros(3, np.float32))
    with pytest.raises(ValueError, match="outside"):
        windows.window_at(prep, length)


def test_relative_action_chunks(written, episodes):
    """model.relative_actions: each chunk minus the state at t in action layout, normalised by
    the ``relative_action`` statistics, which cover exactly the (t, k) pairs the loader builds;
    the evaluation side's inverse (``policies.decode_chunk``: unnormalise, add reference(state_t)
    of the raw state, threshold the gripper) gives the raw actions back, for both layouts."""
    from posa_jax import actions as actions_lib
    from posa_jax.policies import decode_chunk
    data_dir, path = written
    ds = rlds.load_dataset(data_dir)
    stats = ds.stats
    want = episodes[source_index(path)["train"][0]]
    st = want["state"][7]
    ref = actions_lib.reference(st)
    np.testing.assert_array_equal(ref[0:3], st[8:11])     # ee position
    np.testing.assert_array_equal(ref[3:9], st[11:17])    # ee rot6d
    np.testing.assert_array_equal(ref[9:16], st[0:7])     # joints
    assert ref[16] == 0.0                                 # gripper stays absolute
    prep = windows.prepare_episode(ds[0], stats, ByteTokenizer(context_length=48), relative=True)
    prep_abs = windows.prepare_episode(ds[0], stats, ByteTokenizer(context_length=48))
    length = len(want["action"])
    for t in (0, 7, length - 3):
        w = windows.window_at(prep, t)
        idx, _ = windows.chunk_indices(t, length)
        raw = want["action"][idx]
        back = np.asarray(decode_chunk(w["actions"], want["state"][t], stats, True))
        np.testing.assert_allclose(back[:, :-1], raw[:, :-1], atol=2e-6)
        np.testing.assert_array_equal(back[:, -1], raw[:, -1] > 0.5)
        w_abs = windows.window_at(prep_abs, t)
        back = np.asarray(decode_chunk(w_abs["actions"], want["state"][t], stats, False))
        np.testing.assert_allclose(back[:, :-1], raw[:, :-1], atol=2e-6)
    pairs = np.concatenate([actions_lib.relative_chunks(episodes[i]["state"],
                                                       episodes[i]["action"], 30)
                            for i in source_index(path)["train"]])
    np.testing.assert_allclose(stats["relative_action"]["mean"], pairs.mean(0), rtol=1e-6,
                               atol=1e-7)
    no_rel = {k: v for k, v in stats.items() if k != "relative_action"}
    with pytest.raises(ValueError, match="no 'relative_action' statistics.*relative_actions=False"):
        windows.prepare_episode(ds[0], no_rel, ByteTokenizer(context_length=48), relative=True)


def test_chunk_step_statistics(written, episodes):
    """model.chunk_step_stats: ``relative_action_steps`` holds one mean and std per chunk step
    k over the same (t, k) pairs (so its k-average of means is the per-dimension mean); a
    window's chunk normalised with them has, over all windows, mean 0 and std 1 at every k
    (where the std is above the floor), and ``decode_chunk`` inverts it; statistics without
    the entry, or for another chunk length, are refused with the fix."""
    from posa_jax import actions as actions_lib
    from posa_jax.policies import decode_chunk
    ds = rlds.load_dataset(written[0])
    stats = ds.stats
    train = [episodes[i] for i in source_index(written[1])["train"]]
    pairs = np.concatenate([actions_lib.relative_chunks(e["state"], e["action"], 30).reshape(
        len(e["action"]), 30, -1) for e in train])                            # [N, K, A]
    steps = stats["relative_action_steps"]
    assert np.asarray(steps["std"]).shape == (30, 17)
    np.testing.assert_allclose(steps["std"], pairs.std(0), rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(np.mean(steps["mean"], 0), stats["relative_action"]["mean"],
                               rtol=1e-5, atol=1e-7)
    tok = ByteTokenizer(context_length=48)
    ws, raws, states = [], [], []
    for i, e in enumerate(train):
        prep = windows.prepare_episode(ds[i], stats, tok, relative=True, chunk_steps=True)
        for t in range(len(e["action"])):
            ws.append(windows.window_at(prep, t)["actions"])
            raws.append(e["action"][windows.chunk_indices(t, len(e["action"]))[0]])
            states.append(e["state"][t])
    ws = np.stack(ws)                                                         # [N, K, A]
    moving = np.asarray(steps["std"]) > stats["std_floor"]
    np.testing.assert_allclose(ws.mean(0)[moving], 0.0, atol=1e-4)
    np.testing.assert_allclose(ws.std(0)[moving], 1.0, rtol=1e-4)
    back = np.asarray(decode_chunk(ws, np.stack(states), stats, True, chunk_steps=True))
    np.testing.assert_allclose(back[..., :-1], np.stack(raws)[..., :-1], atol=5e-6)
    no_steps = {k: v for k, v in stats.items() if k != "relative_action_steps"}
    with pytest.raises(ValueError, match="no 'relative_action_steps'.*chunk_step_stats=False"):
        make_loader(written, relative=True, chunk_steps=True, stats=no_steps)
    with pytest.raises(ValueError, match="chunks of 30 steps, the model's chunk is 20"):
        actions_lib.require_chunk_steps(stats, 20)
    with pytest.raises(ValueError, match="needs relative=True"):
        make_loader(written, chunk_steps=True)


def make_loader(written, **kw):
    ds = rlds.load_dataset(written[0])
    args = dict(batch_size=8, seed=5, block_episodes=2, prefetch=2, stats=ds.stats)
    args.update(kw)
    return windows.WindowLoader(ds, ByteTokenizer(context_length=48), **args)


def take(iterator, n):
    return [next(iterator) for _ in range(n)]


def assert_same_batches(a, b):
    assert len(a) == len(b)
    for x, y in zip(a, b):
        assert x.keys() == y.keys()
        for k in x:
            np.testing.assert_array_equal(x[k], y[k], err_msg=k)


def test_batch_keys_and_dtypes(written):
    batch = next(iter(make_loader(written)))
    want = {"images": (np.uint8, (8, 2, H, W, 3)), "state": (np.float32, (8, 17)),
            "actions": (np.float32, (8, 30, 17)), "action_mask": (np.bool_, (8, 30)),
            "tokens": (np.int32, (8, 48)), "ee_pos": (np.float32, (8, 3)),
            "task_point": (np.float32, (8, 3)), "task_valid": (np.bool_, (8,)),
            "cam_K": (np.float32, (8, 2, 3, 3)), "cam_pose": (np.float32, (8, 2, 4, 4)),
            "grasp_pose": (np.float32, (8, 5)), "hand_yaw": (np.float32, (8,))}
    assert {k: (v.dtype.type, v.shape) for k, v in batch.items()} == want


def test_ee_action_chunks_and_grasp_pose(written, episodes):
    """action_mode="ee": a window's chunk is the demo's TCP commands (position, yaw, gripper)
    relative to the TCP at t, normalised per chunk step with ``ee_action_steps``; the policy's
    codec decodes it back to the demo's commands. The oracle's grasp pose is the TCP at the
    first close and (cos 2y, sin 2y) of the yaw commanded there."""
    from posa_jax import actions as actions_lib
    ds = rlds.load_dataset(written[0])
    stats = ds.stats
    assert np.asarray(stats[actions_lib.EE_STATS]["std"]).shape == (30, 5)
    want = episodes[source_index(written[1])["train"][0]]
    codec = actions_lib.Codec("ee", stats, 30)
    prep = windows.prepare_episode(ds[0], stats, ByteTokenizer(context_length=48), codec)
    cmd = actions_lib.ee_command(want["action"])
    n = len(cmd)
    for t in (0, 5, n - 2):
        w = windows.window_at(prep, t)
        assert w["actions"].shape == (30, 5)
        back = codec.decode(w["actions"], want["state"][t])
        idx, _ = windows.chunk_indices(t, n)
        np.testing.assert_allclose(back[:, :3], cmd[idx, :3], atol=2e-6)
        np.testing.assert_allclose(actions_lib.wrap_angle(back[:, 3] - cmd[idx, 3]), 0,
                                   atol=2e-5)
        np.testing.assert_array_equal(back[:, 4], cmd[idx, 4] > 0.5)
        hand = actions_lib.yaw_of_rot6d(np.asarray(want["state"][t, 11:17], np.float64))
        np.testing.assert_allclose(w["hand_yaw"], hand, atol=1e-6)
    close = windows.first_close_index(want["gripper_closed"])
    yaw = actions_lib.yaw_of_rot6d(want["action"][close, 3:9].astype(np.float64))
    np.testing.assert_allclose(w["grasp_pose"], np.r_[want["ee_pos"][close], np.cos(2 * yaw),
                                                      np.sin(2 * yaw)], atol=1e-6)
    assert windows.first_close_index(np.array([0, 0, 1, 1, 0], bool)) == 2
    assert windows.first_close_index(np.zeros(4, bool)) == 3
    batch = next(iter(make_loader(written, action_mode="ee", relative=True)))
    assert batch["actions"].shape == (8, 30, 5)


def test_loader_epoch_covers_every_window_once(written):
    loader = make_loader(written, drop_remainder=False, num_epochs=1, batch_size=7)
    ds = loader.dataset
    seen = np.concatenate([b["ee_pos"] for b in loader])
    assert len(seen) == loader.num_windows == sum(ds.episode_lengths)
    want = np.concatenate([ds[i]["ee_pos"] for i in range(len(ds))])
    assert sorted(map(tuple, seen)) == sorted(map(tuple, want))
    assert loader.state_dict()["epoch"] == 1 and list(loader) == []


def test_shuffled_batches_keep_each_window_whole(written):
    """Every sample of a shuffled epoch (threaded prefetch) carries the images, state and
    chunk of one and the same step of one episode: found by its end-effector position (unique
    in the synthetic data), its images and state are that step's."""
    loader = make_loader(written, drop_remainder=False, num_epochs=1, batch_size=5)
    ds = loader.dataset
    where = {tuple(ds[i]["ee_pos"][t]): (i, t) for i in range(len(ds))
             for t in range(ds.episode_lengths[i])}
    checked = 0
    for batch in loader:
        for k in range(len(batch["ee_pos"])):
            i, t = where[tuple(batch["ee_pos"][k])]
            ep = ds[i]
            np.testing.assert_array_equal(batch["images"][k, 0], ep["head_image"][t])
            np.testing.assert_array_equal(batch["images"][k, 1], ep["wrist_image"][t])
            np.testing.assert_allclose(
                batch["state"][k], stats_lib.normalize(ep["state"][t], ds.stats, "state"),
                rtol=1e-6, atol=1e-6)
            np.testing.assert_allclose(   # the chunk's first action is the step's own
                batch["actions"][k, 0], stats_lib.normalize(ep["action"][t], ds.stats, "action"),
                rtol=1e-6, atol=1e-6)
            checked += 1
    assert checked == loader.num_windows


def test_loader_deterministic_and_resumes_exactly(written):
    n = len(make_loader(written))  # batches per epoch (drop_remainder)
    first = take(iter(make_loader(written)), n + 5)  # crosses an epoch boundary
    assert_same_batches(first, take(iter(make_loader(written, prefetch=0)), n + 5))
    other = take(iter(make_loader(written, seed=6)), 1)
    assert not np.array_equal(other[0]["ee_pos"], first[0]["ee_pos"])
    epoch0 = np.concatenate([b["ee_pos"] for b in first[:n]])
    epoch1 = np.concatenate([b["ee_pos"] for b in first[n:]])
    assert not np.array_equal(epoch0[: len(epoch1)], epoch1)  # epochs are reshuffled
    for stop in (3, n - 1, n + 2):
        loader = make_loader(written)
        it = iter(loader)
        take(it, stop)
        state = json.loads(json.dumps(it.state_dict()))  # as a checkpoint would keep it
        it.close()
        resumed = make_loader(written)
        resumed.load_state_dict(state)
        assert_same_batches(take(iter(resumed), 3), first[stop: stop + 3])
    with pytest.raises(ValueError, match="batch_size=8 but this loader has 4"):
        make_loader(written, batch_size=4).load_state_dict(state)


def test_prefetch_to_device_tracks_position(written):
    import jax

    loader = make_loader(written)
    reference = take(iter(make_loader(written)), 4)
    devices = windows.prefetch_to_device(iter(loader), size=2)
    got = take(devices, 2)
    assert isinstance(got[0]["images"], jax.Array)
    assert_same_batches([jax.device_get(b) for b in got], reference[:2])
    assert devices.state_dict()["index"] == 16  # two batches of 8 seen, though 4 were fetched
    assert loader.state_dict()["index"] == 32
    resumed = make_loader(written)
    resumed.load_state_dict(devices.state_dict())
    assert_same_batches(take(iter(resumed), 2), reference[2:4])
    mesh = jax.sharding.Mesh(np.array(jax.devices()[:1]), ("data",))
    sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("data"))
    sharded = next(windows.prefetch_to_device(iter(make_loader(written)), 1, sharding))
    assert sharded["actions"].sharding == sharding


def test_decode_threads_give_the_same_batches(written):
    n = len(make_loader(written)) + 3
    want = take(iter(make_loader(written)), n)
    loader = make_loader(written, decode_threads=2)
    try:
        assert_same_batches(take(iter(loader), n), want)
    finally:
        loader.close()


def test_shards_split_global_batches(written):
    whole = take(iter(make_loader(written, batch_size=16)), 4)
    parts = [take(iter(make_loader(written, batch_size=8, num_shards=2, shard_index=h)), 4)
             for h in range(2)]
    for k in range(4):
        for key in whole[k]:
            np.testing.assert_array_equal(
                whole[k][key], np.concatenate([parts[0][k][key], parts[1][k][key]]))
    with pytest.raises(ValueError, match="shard_index 2 must be in"):
        make_loader(written, num_shards=2, shard_index=2)
