"""RLDS dataset round trip, statistics, windows and the resumable loader, on real TFDS files.

Synthetic episodes (16x16 images, 36-44 steps, 5 episodes) keep this under a few seconds; the
sim is not needed.
"""

import json
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from posa_jax.data import rlds, stats as stats_lib, windows
from posa_jax.tokenizer import ByteTokenizer

H = W = 16
NUM_EPISODES = 5
ARRAY_KEYS = ("head_image", "wrist_image", "state", "ee_pos", "gripper_closed", "cam_K",
              "cam_pose", "action", "reward", "discount", "is_first", "is_last", "is_terminal")


def make_episode(i: int, length: int | None = None, size: int = H) -> dict:
    """A synthetic episode: random images and floats, gripper closes at T/3, opens at 2T/3."""
    rng = np.random.default_rng(100 + i)
    length = 36 + 2 * i if length is None else length
    closed = np.zeros((length,), bool)
    closed[length // 3: 2 * length // 3] = True
    steps = np.arange(length)

    def normal(*shape):
        return rng.normal(size=shape).astype(np.float32)

    return {
        "head_image": rng.integers(0, 256, (length, size, size, 3), dtype=np.uint8),
        "wrist_image": rng.integers(0, 256, (length, size, size, 3), dtype=np.uint8),
        "state": normal(length, 17) * 0.5 + 1.0, "ee_pos": normal(length, 3),
        "gripper_closed": closed, "cam_K": normal(length, 2, 3, 3),
        "cam_pose": normal(length, 2, 4, 4), "action": normal(length, 17) * 2.0 - 0.5,
        "reward": (steps == length - 1).astype(np.float32),
        "discount": np.linspace(1.0, 0.5, length, dtype=np.float32),
        "is_first": steps == 0, "is_last": steps == length - 1,
        "is_terminal": steps == length - 1,
        "language_instruction": f"pick up the bottle ({i}) — ünïcode",
        "episode_metadata": {"object": f"obj{i}", "condition": "basic", "seed": 7 * i,
                             "grid_cell": i % 25}}


@pytest.fixture(scope="module")
def episodes():
    return [make_episode(i) for i in range(NUM_EPISODES)]


@pytest.fixture(scope="module")
def written(episodes, tmp_path_factory):
    data_dir = str(tmp_path_factory.mktemp("data"))
    path = rlds.write_episodes(episodes, data_dir, splits={"train": 0.8, "val": 0.2}, seed=3)
    return data_dir, path


def source_index(path):
    with open(os.path.join(path, rlds.EPISODES_FILE)) as f:
        return json.load(f)["source_index"]


def assert_same_episode(got, want):
    for key in ARRAY_KEYS:
        assert got[key].dtype == np.asarray(want[key]).dtype, key
        np.testing.assert_array_equal(got[key], want[key], err_msg=key)
    assert got["language_instruction"] == want["language_instruction"]
    assert got["episode_metadata"] == want["episode_metadata"]


def test_round_trip_bit_exact(written, episodes):
    data_dir, path = written
    assert path == os.path.join(data_dir, "posa_sim_grasp", "1.0.0")
    index = source_index(path)
    assert sorted(index["train"] + index["val"]) == list(range(NUM_EPISODES))
    assert (len(index["train"]), len(index["val"])) == (4, 1)
    for split, ids in index.items():
        ds = rlds.load_dataset(data_dir, split=split)
        assert len(ds) == len(ids)
        assert ds.episode_lengths == [len(episodes[i]["action"]) for i in ids]
        for j, i in enumerate(ids):
            assert_same_episode(ds[j], episodes[i])
    assert not [f for f in os.listdir(data_dir) if f.startswith(".")], "temp folder left behind"


def test_reading_needs_no_tensorflow(written):
    """A fresh interpreter reads the dataset without TensorFlow ever entering sys.modules."""
    data_dir, _ = written
    code = textwrap.dedent(f"""
        import sys
        from posa_jax.data import rlds
        ds = rlds.load_dataset({data_dir!r}, split="train")
        ep = ds[0]
        assert ep["head_image"].shape[1:] == ({H}, {W}, 3), ep["head_image"].shape
        assert "tensorflow" not in sys.modules
        print("ok", len(ds))
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    assert out.returncode == 0, out.stderr[-2000:]
    assert "ok 4" in out.stdout


def test_iterable_input_and_explicit_splits(tmp_path, episodes):
    path = rlds.write_episodes((e for e in episodes[:3]), str(tmp_path), name="gen_test",
                               splits={"train": [0, 2], "val": [1]})
    train = rlds.load_dataset(str(tmp_path), "gen_test", "train")
    val = rlds.load_dataset(str(tmp_path), "gen_test", "val")
    assert (len(train), len(val)) == (2, 1)
    assert_same_episode(train[1], episodes[2])
    assert_same_episode(val[0], episodes[1])
    assert source_index(path) == {"train": [0, 2], "val": [1]}


def test_existing_version_is_kept(written, episodes, tmp_path):
    data_dir, path = written
    before = {f: os.path.getsize(os.path.join(path, f)) for f in os.listdir(path)}
    with pytest.raises(FileExistsError, match="overwrite=True"):
        rlds.write_episodes(episodes, data_dir, splits={"train": 0.8, "val": 0.2})
    assert {f: os.path.getsize(os.path.join(path, f)) for f in os.listdir(path)} == before
    # A failing overwrite leaves the old version as it was.
    own = str(tmp_path)
    rlds.write_episodes(episodes[:2], own, splits={"train": 1.0})
    bad = episodes[:2] + [dict(episodes[2], action=np.zeros((40, 5), np.float32))]
    with pytest.raises(ValueError, match=r"episode 2: action has per-step shape \(5,\)"):
        rlds.write_episodes(bad, own, splits={"train": 1.0}, overwrite=True)
    assert len(rlds.load_dataset(own)) == 2
    rlds.write_episodes(episodes[:3], own, splits={"train": 1.0}, overwrite=True)
    assert len(rlds.load_dataset(own)) == 3
    assert not [f for f in os.listdir(own) if f.startswith(".")]


def test_bad_episodes_are_rejected(tmp_path, episodes):
    float_image = dict(episodes[0], head_image=episodes[0]["head_image"] / 255.0)
    with pytest.raises(ValueError, match="images must be uint8"):
        rlds.write_episodes([float_image, episodes[1]], str(tmp_path))
    no_meta = {k: v for k, v in episodes[0].items() if k != "episode_metadata"}
    with pytest.raises(ValueError, match="episode_metadata"):
        rlds.write_episodes(iter([no_meta, episodes[1]]), str(tmp_path))
    with pytest.raises(ValueError, match="cannot fill 2 non-empty splits"):
        rlds.write_episodes(episodes[:1], str(tmp_path))
    with pytest.raises(ValueError, match="sum to 1"):
        rlds.write_episodes(episodes, str(tmp_path), splits={"train": 0.9, "val": 0.2})
    assert os.listdir(tmp_path) == []


def test_assign_splits():
    got = rlds.assign_splits(10, {"train": 0.9, "val": 0.1}, seed=0)
    assert (len(got["train"]), len(got["val"])) == (9, 1)
    assert sorted(got["train"] + got["val"]) == list(range(10))
    assert got == rlds.assign_splits(10, {"train": 0.9, "val": 0.1}, seed=0)
    assert got != rlds.assign_splits(10, {"train": 0.9, "val": 0.1}, seed=1)
    small = rlds.assign_splits(3, {"train": 0.95, "val": 0.05})
    assert (len(small["train"]), len(small["val"])) == (2, 1)
    with pytest.raises(ValueError, match="overlap"):
        rlds.assign_splits(4, {"train": [0, 1], "val": [1]})
    with pytest.raises(ValueError, match="outside"):
        rlds.assign_splits(4, {"train": [0, 9]})


def test_missing_dataset_error(tmp_path, written):
    with pytest.raises(FileNotFoundError, match="python -m posa_jax.data.generate"):
        rlds.load_dataset(str(tmp_path / "nowhere"))
    (tmp_path / "junk").mkdir()
    with pytest.raises(FileNotFoundError, match=r"holds no datasets \(entries: \['junk'\]\)"):
        rlds.load_dataset(str(tmp_path))
    data_dir, _ = written
    with pytest.raises(FileNotFoundError, match="it holds: posa_sim_grasp/1.0.0"):
        rlds.load_dataset(data_dir, name="other_set")
    with pytest.raises(ValueError, match=r"no split 'test'.*\['train', 'val'\]"):
        rlds.load_dataset(data_dir, split="test")


def test_check_compatible(written):
    ds = rlds.load_dataset(written[0])
    spec = rlds.check_compatible(ds, H, 17, 2, state_dim=17)
    assert spec == rlds.EpisodeSpec(image_size=(H, W), state_dim=17, action_dim=17)
    rlds.check_compatible(ds.info, (H, W), 17, 2)
    with pytest.raises(ValueError, match="image size: dataset 16x16, config 32x32"):
        rlds.check_compatible(ds, 32, 17, 2)
    with pytest.raises(ValueError, match="action width: dataset 17, config 14"):
        rlds.check_compatible(ds.info, H, 14, 2)
    with pytest.raises(ValueError, match="cameras: dataset 2, config 3"):
        rlds.check_compatible(ds, H, 17, 3)


def test_stats_json_matches_numpy(written, episodes):
    _, path = written
    stats_path = os.path.join(path, rlds.STATS_FILE)
    assert os.path.isfile(stats_path)
    stats = stats_lib.load_stats(stats_path)
    assert stats == rlds.load_dataset(written[0]).stats
    train = [episodes[i] for i in source_index(path)["train"]]
    assert stats["split"] == "train" and stats["num_episodes"] == 4
    for key in ("state", "action"):
        x = np.concatenate([e[key] for e in train]).astype(np.float64)
        assert stats["num_steps"] == x.shape[0]
        want = {"mean": x.mean(0), "std": x.std(0), "min": x.min(0), "max": x.max(0),
                "q01": np.quantile(x, 0.01, axis=0), "q99": np.quantile(x, 0.99, axis=0)}
        for field, value in want.items():
            np.testing.assert_allclose(stats[key][field], value, rtol=1e-12, err_msg=field)
    # save/load round trip, a folder path works too.
    copy = stats_lib.save_stats(stats, os.path.join(path + "_copy", "stats.json"))
    assert stats_lib.load_stats(os.path.dirname(copy)) == stats
    with pytest.raises(FileNotFoundError, match="no normalisation statistics"):
        stats_lib.load_stats(os.path.join(path, "missing.json"))


def test_normalize_round_trip_and_floor():
    x = np.array([[1.0, 5.0], [3.0, 5.0]], np.float32)  # second dim is constant
    entry = stats_lib.array_stats(x)
    stats = {"std_floor": 1e-3, "state": entry, "action": entry}
    y = stats_lib.normalize(x, stats, "state")
    assert y.dtype == np.float32
    np.testing.assert_allclose(y, [[-1.0, 0.0], [1.0, 0.0]])
    np.testing.assert_allclose(stats_lib.normalize(np.float32([[2.0, 5.002]]), stats, "state"),
                               [[0.0, 2.0]], rtol=1e-3)  # the floor, not a zero std
    np.testing.assert_allclose(stats_lib.unnormalize(y, stats, "state"), x, rtol=1e-6)
    with pytest.raises(ValueError, match="width 3 but the statistics have 2"):
        stats_lib.normalize(np.zeros((3,), np.float32), stats, "action")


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
    unnormalise + reference(state_t) gives the raw actions back."""
    from posa_jax import actions as actions_lib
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
    length = len(want["action"])
    for t in (0, 7, length - 3):
        w = windows.window_at(prep, t)
        idx, _ = windows.chunk_indices(t, length)
        back = actions_lib.to_absolute(
            stats_lib.unnormalize(w["actions"], stats, "relative_action"), want["state"][t])
        np.testing.assert_allclose(back, want["action"][idx], atol=2e-6)
    pairs = np.concatenate([actions_lib.relative_chunks(episodes[i]["state"],
                                                       episodes[i]["action"], 30)
                            for i in source_index(path)["train"]])
    np.testing.assert_allclose(stats["relative_action"]["mean"], pairs.mean(0), rtol=1e-6,
                               atol=1e-7)
    no_rel = {k: v for k, v in stats.items() if k != "relative_action"}
    with pytest.raises(ValueError, match="no 'relative_action' statistics.*relative_actions=False"):
        windows.prepare_episode(ds[0], no_rel, ByteTokenizer(context_length=48), relative=True)


def make_loader(written, **kw):
    ds = rlds.load_dataset(written[0])
    args = dict(batch_size=8, seed=5, block_episodes=2, prefetch=2)
    args.update(kw)
    return windows.WindowLoader(ds, ByteTokenizer(context_length=48), ds.stats, **args)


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
            "cam_K": (np.float32, (8, 2, 3, 3)), "cam_pose": (np.float32, (8, 2, 4, 4))}
    assert {k: (v.dtype.type, v.shape) for k, v in batch.items()} == want


def test_loader_epoch_covers_every_window_once(written):
    loader = make_loader(written, drop_remainder=False, num_epochs=1, batch_size=7)
    ds = loader.dataset
    seen = np.concatenate([b["ee_pos"] for b in loader])
    assert len(seen) == loader.num_windows == sum(ds.episode_lengths)
    want = np.concatenate([ds[i]["ee_pos"] for i in range(len(ds))])
    assert sorted(map(tuple, seen)) == sorted(map(tuple, want))
    assert loader.state_dict()["epoch"] == 1 and list(loader) == []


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
