"""Tables, plots and rollout videos (matplotlib / imageio; no JAX)."""

from __future__ import annotations

import os

import numpy as np

TASK_RGB = np.array([40, 220, 60], np.float32)   # green: task anchor (paper figures)
END_RGB = np.array([230, 40, 40], np.float32)    # red: end-effector anchor


def _agg():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def results_table(results: dict) -> str:
    """Markdown table like the paper's Table 1: rows policies, columns conditions + average;
    cells 'success % [95% interval]' with the trial count in the header."""
    conds = results["meta"]["conditions"]
    head = "| Policy | " + " | ".join(c.replace("_", " ") for c in conds) + " | Average |"
    lines = [head, "|" + "---|" * (len(conds) + 2)]
    for name, cells in results["policies"].items():
        row, rates = [], []
        for c in conds:
            cell = cells[c]
            lo, hi = cell["ci95"]
            rates.append(cell["success_rate"])
            row.append(f"{100 * cell['success_rate']:.1f} [{100 * lo:.0f}, {100 * hi:.0f}]")
        lines.append(f"| {name} | " + " | ".join(row) + f" | {100 * np.mean(rates):.1f} |")
    n = {cells[c]["trials"] for cells in results["policies"].values() for c in conds}
    lines.append("")
    lines.append(f"Success rate in % with 95% Wilson intervals; {sorted(n)} trials per cell.")
    extra = ["", "| Policy | Condition | steps to success | path length (m) | reversals | "
             "ms per call |", "|---|---|---|---|---|---|"]
    fmt = lambda v, f: "-" if v is None else format(v, f)  # noqa: E731
    for name, cells in results["policies"].items():
        for c in conds:
            cell = cells[c]
            extra.append(f"| {name} | {c} | {fmt(cell['steps_to_success'], '.1f')} | "
                         f"{fmt(cell['path_length'], '.3f')} | {fmt(cell['reversals'], '.1f')} | "
                         f"{fmt(cell.get('inference_ms_per_call'), '.2f')} |")
    return "\n".join(lines + extra) + "\n"


def distance_curves(results: dict, path: str) -> None:
    """Distance from the end effector to the grasp point over time: median and quartile band
    per policy (paper Figure 1), one panel per condition."""
    plt = _agg()
    conds = results["meta"]["conditions"]
    fig, axes = plt.subplots(1, len(conds), figsize=(3.2 * len(conds), 2.8), squeeze=False,
                             sharey=True)
    for ax, c in zip(axes[0], conds):
        for name, cells in results["policies"].items():
            d = cells[c]["distance_curve"]
            t = np.arange(len(d["median"]))
            (line,) = ax.plot(t, d["median"], label=name)
            ax.fill_between(t, d["q25"], d["q75"], color=line.get_color(), alpha=0.2)
        ax.set_title(c.replace("_", " "), fontsize=9)
        ax.set_xlabel("control step")
    axes[0][0].set_ylabel("distance to grasp point (m)")
    axes[0][-1].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def overlay_maps(image: np.ndarray, maps: np.ndarray) -> np.ndarray:
    """image uint8 [H, W, 3], maps [Q, gh, gw] in [0, 1] (task, end) -> uint8 overlay."""
    h, w, _ = image.shape
    out = image.astype(np.float32)
    for q, rgb in zip(range(maps.shape[0]), (TASK_RGB, END_RGB)):
        m = maps[q]
        up = np.kron(m, np.ones((h // m.shape[0], w // m.shape[1])))[..., None]
        out = out * (1 - 0.6 * up) + rgb * 0.6 * up
    return np.clip(out, 0, 255).astype(np.uint8)


def write_videos(traj: dict, folder: str, label: str, names, idx) -> list[str]:
    """GIFs with both cameras side by side and the anchor maps overlaid (right pair)."""
    import imageio.v2 as imageio
    os.makedirs(folder, exist_ok=True)
    images = np.asarray(traj["images"])           # [T, B, C, H, W, 3]
    maps = np.asarray(traj["maps"]) if "maps" in traj else None  # [T, B, Q, C, N]
    done = np.asarray(traj["done"])
    paths = []
    for b in range(images.shape[1]):
        t_end = int(done[:, b].argmax()) + 1 if done[:, b].any() else images.shape[0]
        frames = []
        for t in range(t_end):
            cams = [images[t, b, c] for c in range(images.shape[2])]
            row = list(cams)
            if maps is not None:
                n = maps.shape[-1]
                g = int(round(np.sqrt(n)))
                for c, cam in enumerate(cams):
                    row.append(overlay_maps(cam, maps[t, b, :, c].reshape(-1, g, g)))
            frames.append(np.concatenate(row, axis=1))
        path = os.path.join(folder, f"{label}_{b}_{names[int(idx[b])]}.gif".replace(" ", "_"))
        imageio.mimsave(path, frames, duration=0.05, loop=0)
        paths.append(path)
    return paths


def loss_curves(history: list[dict], path: str, title: str = "") -> None:
    """Training loss terms and validation loss against step (from train_history.json)."""
    plt = _agg()
    fig, ax = plt.subplots(figsize=(6, 3.5))
    train = [h for h in history if "loss" in h]
    for key in ("loss", "action", "focal", "contrastive"):
        if train and key in train[0]:
            ax.plot([h["step"] for h in train], [h[key] for h in train], label=key)
    val = [h for h in history if "val_loss" in h]
    if val:
        ax.plot([h["step"] for h in val], [h["val_loss"] for h in val], "k--", label="val loss")
    ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def seed_spread(cells: dict, path: str | None, title: str = "", ylabel: str = "success rate",
                ax=None, seed_names=None) -> None:
    """The spread between training seeds against the episode intervals: one column per variant,
    each seed's rate with its 95% interval (dots and whiskers, one colour per seed) and the rate
    pooled over the seeds with its interval (a grey band and line).

    ``cells[variant]``: a cell pooled over seeds (``experiments/tables.pool_seeds`` or
    ``pooled``): ``success_rate``, ``ci95`` and ``seeds`` = [per-seed cell, ...], the i-th
    of every variant trained with the same seed, named ``seed_names[i]`` in the legend (default
    'seed #i'). With ``ax`` (a matplotlib axes) it draws there and saves nothing."""
    plt = _agg()
    fig = None
    if ax is None:
        fig, ax = plt.subplots(figsize=(1.2 + 1.5 * len(cells), 3.2))
    labelled = set()   # seed places already in the legend
    for x, cell in enumerate(cells.values()):
        lo, hi = cell["ci95"]
        ax.fill_between([x - 0.35, x + 0.35], lo, hi, color="0.85", zorder=0)
        ax.plot([x - 0.35, x + 0.35], [cell["success_rate"]] * 2, color="0.3", zorder=1)
        seeds = cell.get("seeds", [])
        offsets = np.linspace(-0.2, 0.2, len(seeds)) if len(seeds) > 1 else [0.0]
        for i, (dx, s) in enumerate(zip(offsets, seeds)):  # colour: the seed's place
            r, (slo, shi) = s["success_rate"], s["ci95"]
            legend = seed_names[i] if seed_names and i < len(seed_names) else f"seed #{i}"
            ax.errorbar(x + dx, r, yerr=[[r - slo], [shi - r]], fmt="o", ms=4, capsize=2,
                        color=f"C{i}", zorder=2, label=None if i in labelled else legend)
            labelled.add(i)
    ax.set_xticks(range(len(cells)))
    ax.set_xticklabels(list(cells), fontsize=8)
    ax.set_xlim(-0.6, len(cells) - 0.4)
    ax.set_ylim(0, min(1.0, 0.1 + max(max(s["ci95"][1] for s in c.get("seeds", [c]))
                                       for c in cells.values())))
    ax.set_ylabel(ylabel)
    ax.legend(fontsize=7, loc="upper right")
    ax.set_title(title or "per seed (dots, 95% CI) and pooled over seeds (band)", fontsize=9)
    if fig is not None:
        fig.tight_layout()
        fig.savefig(path, dpi=130)
        plt.close(fig)
