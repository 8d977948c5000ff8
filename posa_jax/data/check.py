"""Read every episode of a written dataset once and list the ones that cannot be read.

    python -m posa_jax.data.check DATA_DIR [--name posa_sim_grasp] [--version 1.0.0]

Each episode of each split is read from its array_record file and decoded in full (every
step, every image), as the loader would. The report names each bad episode's split, index
and file and the reader's error; the exit status is 1 when any is bad, 0 otherwise. A run can
leave them out with ``--config.data.skip_bad_episodes=True`` (``train`` then scans its splits
with ``scan`` at start).
"""

from __future__ import annotations

import argparse
import json
import sys

from posa_jax.data import rlds


def scan(dataset, progress: bool = False) -> list[dict]:
    """[{split, episode, file, error}] for every episode of ``dataset`` (an
    ``rlds.EpisodeDataset``) that cannot be read and decoded."""
    bad = []
    for i in range(len(dataset)):
        try:
            dataset[i]                  # reads and decodes every step (``from_rlds``)
        except rlds.DatasetReadError as err:
            bad.append(dict(split=err.split, episode=err.episode, file=err.file,
                            error=err.why))
        if progress and (i + 1) % 50 == 0:
            print(f"[check] {dataset.split}: {i + 1}/{len(dataset)} read, {len(bad)} bad",
                  file=sys.stderr)
    return bad


def check(data_dir: str, name: str = rlds.DEFAULT_NAME, version: str | None = None,
          progress: bool = True) -> dict:
    """{path, splits: {split: episodes}, bad: [...]} over every split of the dataset."""
    path = rlds.dataset_path(data_dir, name, version)
    import tensorflow_datasets as tfds
    splits = sorted(tfds.builder_from_directory(path).info.splits)
    out = dict(path=path, splits={}, bad=[])
    for split in splits:
        ds = rlds.load_dataset(data_dir, name, split, version)
        out["splits"][split] = len(ds)
        out["bad"] += scan(ds, progress)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data_dir")
    ap.add_argument("--name", default=rlds.DEFAULT_NAME)
    ap.add_argument("--version", default=None)
    ap.add_argument("--json", action="store_true", help="print the report as JSON")
    args = ap.parse_args(argv)
    try:
        report = check(args.data_dir, args.name, args.version)
    except (FileNotFoundError, ValueError) as err:
        print(f"[check] {err}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        total = sum(report["splits"].values())
        print(f"{report['path']}: {total} episodes in {len(report['splits'])} splits, "
              f"{len(report['bad'])} unreadable")
        for b in report["bad"]:
            print(f"  {b['split']} episode {b['episode']} ({b['file']}): {b['error']}")
    return 1 if report["bad"] else 0


if __name__ == "__main__":
    sys.exit(main())
