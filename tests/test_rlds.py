"""RLDS dataset round trip, statistics and errors, on real TFDS files (windows and the loader:
``tests/test_windows.py``).

Synthetic episodes (``tests/synthetic.rlds_episode``: 16x16 images, 36-44 steps, 5 episodes;
fixtures ``episodes`` / ``written`` in ``conftest.py``) keep this under a few seconds; the sim
is not needed.
"""

import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from posa_jax.data import rlds, stats as stats_lib
from tests.synthetic import NUM_RLDS_EPISODES as NUM_EPISODES, RLDS_SIZE as H, source_index

W = H

ARRAY_KEYS = ("head_image", "wrist_image", "state", "ee_pos", "gripper_closed", "cam_K",
              "cam_pose", "action", "reward", "discount", "is_first", "is_last", "is_terminal")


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
    with pytest.raises(ValueError, match=r"trailing shape \(3,\) but the statistics have \(2,\)"):
        stats_lib.normalize(np.zeros((3,), np.float32), stats, "action")


def test_damaged_shards_are_named(tmp_path, written, episodes):
    """Bytes overwritten in the train file and the val file cut short: the first bad read
    names the split, the episode and the file; ``python -m posa_jax.data.check`` lists exactly
    the episodes that cannot be read (exit status 1), and every episode it does not list reads
    back bit-exact; ``without`` leaves the bad ones out for training."""
    import shutil
    from posa_jax.data.check import check
    data_dir, path = written
    copy = tmp_path / "data"
    shutil.copytree(data_dir, copy)
    version = copy / os.path.relpath(path, data_dir)
    train_file = next(version.glob("*-train.array_record-*"))
    raw = bytearray(train_file.read_bytes())
    raw[len(raw) // 2: len(raw) // 2 + 64] = b"\xff" * 64
    train_file.write_bytes(bytes(raw))
    val_file = next(version.glob("*-val.array_record-*"))
    val_file.write_bytes(val_file.read_bytes()[: val_file.stat().st_size * 2 // 3])

    report = check(str(copy), progress=False)
    bad = {(b["split"], b["episode"]) for b in report["bad"]}
    assert ("val", 0) in bad and any(s == "train" for s, _ in bad)
    assert all(b["file"] == str(train_file if b["split"] == "train" else val_file)
               for b in report["bad"])
    index = source_index(path)
    for split, ids in index.items():
        ds = rlds.load_dataset(str(copy), split=split)
        for j, i in enumerate(ids):
            if (split, j) in bad:
                with pytest.raises(rlds.DatasetReadError, match=(
                        f"cannot read episode {j} of split '{split}' of {version} "
                        rf"\(file {ds.shard_of(j)}\).*posa_jax.data.check")):
                    ds[j]
            else:
                assert_same_episode(ds[j], episodes[i])
        kept = ds.without(j for s, j in bad if s == split)
        assert len(kept) == len(ids) - sum(s == split for s, _ in bad)
        assert kept.episode_lengths == [ds.episode_lengths[j] for j in range(len(ids))
                                        if (split, j) not in bad]
    cli = subprocess.run([sys.executable, "-m", "posa_jax.data.check", str(copy)],
                         capture_output=True, text=True, timeout=300)
    assert cli.returncode == 1, cli.stderr[-2000:]
    assert f"{len(bad)} unreadable" in cli.stdout
    assert all(f"{s} episode {j} (" in cli.stdout for s, j in bad)
    clean = subprocess.run([sys.executable, "-m", "posa_jax.data.check", data_dir],
                           capture_output=True, text=True, timeout=300)
    assert clean.returncode == 0 and "0 unreadable" in clean.stdout, clean.stderr[-2000:]
