"""The paper's figures, in the simulated grasp world.

    python -m experiments.figures distance [--results experiments/results/table1/table1.json]
    python -m experiments.figures attention [--with runs/experiments/posa]
                                            [--without runs/experiments/no_anchor_loss]
    python -m experiments.figures grasp_points [--data-dir data_dir --data-name posa_sim_grasp]
    python -m experiments.figures all [--quick]

- distance (Figure 1): distance from the end effector to the grasp point over time, median and
  quartiles per policy and condition, from a table-1 results file (``viz.distance_curves``).
- attention (Figure 3): one evaluation scene, a model trained without and one with the anchor
  loss; per camera: the image, the anchor maps (green task, red end effector), the flow
  transformer's last-layer cross-attention averaged over heads, over the 30 action tokens and
  over the Euler steps, mapped back to the visual token grid of that camera (memory token 0 is
  the time token, then C x Nd visual tokens camera by camera, then text and state), and that
  attention over the image. Each title gives the share of all attention on that camera.
- grasp_points (supplementary): every training episode's task point (the end-effector position
  at its first gripper-close event) projected into the head camera with the episode's own
  cam_K / cam_pose, over the first episode's first head image, coloured by object.
Outputs: experiments/results/figures/ (``--quick``: experiments/results/quick/figures/).
"""

from __future__ import annotations

import argparse
import os
import sys


from posa_jax import runs  # noqa: E402,F401  (import path and XLA flag)
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from posa_jax import anchors, viz  # noqa: E402


# ----------------------------------------------------------------------------- attention
def find_sown(tree, name: str):
    """The first value sown under ``name`` in a nested intermediates dict (flax stores a tuple)."""
    if isinstance(tree, dict) or hasattr(tree, "items"):
        for k, v in tree.items():
            if k == name:
                return v[0] if isinstance(v, tuple) else v
            got = find_sown(v, name)
            if got is not None:
                return got
    return None


def visual_attention(weights: np.ndarray, num_cameras: int, grid: tuple[int, int]) -> dict:
    """weights [S] over the flow memory (token 0 = time, then C * Nd visual tokens, then text,
    state) -> dict(maps [C, gh, gw], visual_share, time, other)."""
    nd = grid[0] * grid[1]
    vis = weights[1:1 + num_cameras * nd]
    return dict(maps=vis.reshape(num_cameras, *grid), visual_share=float(vis.sum()),
                time=float(weights[0]), other=float(weights[1 + num_cameras * nd:].sum()))


def cross_attention(model, params, inputs: dict, rng, steps: int) -> np.ndarray:
    """Last-layer cross-attention [B, S] of the flow transformer, averaged over heads (done
    by the model), action tokens and the ``steps`` Euler steps of one sampled chunk."""
    from posa_jax.models.policy import PosAPolicy
    variables = {"params": params}
    obs_tokens, _ = model.apply(variables, inputs["images"], inputs["tokens"], inputs["state"],
                                method=PosAPolicy.observation_tokens)
    m = model.config.model
    x = jax.random.normal(rng, (inputs["state"].shape[0], m.chunk, m.action_dim), jnp.float32)
    acc = 0.0
    for k in range(steps):
        tau = jnp.full((x.shape[0],), k / steps, jnp.float32)
        v, inter = model.apply(variables, x, tau, obs_tokens, method=PosAPolicy.velocity,
                               mutable=["intermediates"])
        acc = acc + np.asarray(find_sown(inter, "cross_attn_weights"), np.float32).mean(1)
        x = x + v / steps
    return acc / steps


def attention_panel(ckpt: str, condition: str = "basic", seed: int = 0) -> dict:
    """Everything one row pair of Figure 3 needs for one checkpoint."""
    from posa_jax import loading, policies
    from posa_jax.data import stats as stats_lib
    from posa_jax.sim import grasp_trials, objects
    from posa_jax.sim.env import GraspEnv
    config, folder = loading.load_checkpoint(ckpt)
    env = GraspEnv(loading.sim_of(config))
    pol, params, tok = loading.build_learned(config, folder, env, 10).parts()
    targets = tuple(config.eval.objects) or None  # the trained objects
    scenes, keys, names, _ = grasp_trials.make_trials(env, condition, 1, targets or None)
    st = jax.vmap(env.reset)(keys[:1], jax.tree.map(lambda x: x[:1], scenes))
    obs = policies.observe_batch(env, st)
    tokens = jnp.asarray(tok([objects.instruction(names[0])]))
    rng = jax.random.PRNGKey(seed)
    _, maps = pol.chunk(params, obs, tokens, rng)
    inputs = dict(images=obs["images"], tokens=tokens,
                  state=stats_lib.normalize(obs["state"], pol.stats, "state"))
    w = cross_attention(pol.model, params, inputs, rng, int(config.loss.flow_steps))[0]
    m = config.model
    patch = m.clip_vision.patch_size if m.vision_backbone == "clip" else m.dino.patch_size
    g = m.image_size // patch
    gc = m.image_size // m.clip_vision.patch_size
    return dict(images=np.asarray(obs["images"][0]), anchor=np.asarray(maps[0]).reshape(
        maps.shape[1], maps.shape[2], gc, gc), attn=visual_attention(w, m.num_cameras, (g, g)),
        target=names[0], label=os.path.basename(os.path.normpath(ckpt)))


def plot_attention(panels: list[dict], titles: list[str], path: str) -> None:
    plt = viz._agg()
    cams = ("head", "wrist")
    rows = [(p, t, c) for p, t in zip(panels, titles) for c in range(p["images"].shape[0])]
    fig, axes = plt.subplots(len(rows), 4, figsize=(9, 2.3 * len(rows)), squeeze=False)
    for ax_row, (p, title, c) in zip(axes, rows):
        img = p["images"][c]
        h, w = img.shape[:2]
        a = p["attn"]["maps"][c]
        share = float(a.sum())
        a = a / max(float(a.max()), 1e-9)
        shown = [img, viz.overlay_maps(img, p["anchor"][:, c]), None, img]
        for k, (ax, im) in enumerate(zip(ax_row, shown)):
            if k == 2:
                ax.imshow(a, cmap="jet", vmin=0, vmax=1)
            else:
                ax.imshow(im, extent=(0, w, h, 0))
            if k == 3:
                ax.imshow(a, cmap="jet", alpha=0.5, extent=(0, w, h, 0), vmin=0, vmax=1,
                          interpolation="bilinear")
            ax.set_xticks([])
            ax.set_yticks([])
        ax_row[0].set_ylabel(f"{title}\n{cams[c] if c < 2 else c}", fontsize=8)
        ax_row[2].set_title(f"share of attention {share:.2f}", fontsize=7)
    for k, name in enumerate(("input", "anchor maps M", "last-layer cross-attn",
                              "attention overlay")):
        axes[0][k].set_title(name + (f"\n{axes[0][k].get_title()}" if k == 2 else ""),
                             fontsize=8)
    fig.suptitle(f"target: {panels[-1]['target']}", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


# ----------------------------------------------------------------------------- grasp points
def first_seed_runs(results: dict) -> dict:
    """The results to draw distance curves from. A table trained with several seeds keeps its
    per-episode curves only in each run's cells (``runs``; the pooled cells have counts), so
    each variant is drawn from its first seed's run, labelled with that seed."""
    if "runs" not in results or "groups" not in results:
        return results
    seeds = results.get("seeds") or [0]
    pols = {f"{v} (seed {seeds[0]})": results["runs"][rs[0]]
            for v, rs in results["groups"].items()}
    return dict(results, policies=pols)


def first_close(closed: np.ndarray) -> int | None:
    """Index of the first open -> closed change of a [T] gripper signal, or None."""
    ev = np.asarray(anchors.gripper_events(np.asarray(closed, bool))) & np.asarray(closed, bool)
    return int(np.argmax(ev)) if ev.any() else None


def grasp_points(data_dir: str, name: str, split: str = "train", max_episodes: int = 0):
    """(background head image, uv [N, 2], object names [N]) over a dataset split."""
    from posa_jax.data import rlds
    ds = rlds.load_dataset(data_dir, name, split)
    n = len(ds) if max_episodes <= 0 else min(max_episodes, len(ds))
    uvs, objs, background = [], [], None
    for i in range(n):
        ep = ds[i]
        if background is None:
            background = ep["head_image"][0]
        t = first_close(ep["gripper_closed"])
        if t is None:
            continue
        uv, _, ok = anchors.project_points(ep["ee_pos"][t], ep["cam_K"][t, 0], ep["cam_pose"][t, 0],
                                           background.shape[:2])
        if bool(ok):
            uvs.append(np.asarray(uv))
            objs.append(ep["episode_metadata"]["object"])
    return background, np.asarray(uvs).reshape(-1, 2), objs


def plot_grasp_points(background, uv, objs, path: str) -> None:
    plt = viz._agg()
    fig, ax = plt.subplots(figsize=(4.5, 4.5))
    h, w = background.shape[:2]
    ax.imshow(background, extent=(0, w, h, 0))
    for o in sorted(set(objs)):
        sel = np.asarray([x == o for x in objs])
        ax.scatter(uv[sel, 0], uv[sel, 1], s=10, label=f"{o} ({sel.sum()})", alpha=0.8)
    ax.set_xlim(0, w)
    ax.set_ylim(h, 0)
    ax.set_title(f"task points of {len(objs)} episodes (head camera)", fontsize=9)
    ax.legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


# ----------------------------------------------------------------------------- CLI
def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("figure", choices=["distance", "attention", "grasp_points", "all"])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--results", default=None, help="table-1 JSON (distance)")
    ap.add_argument("--with", dest="with_ckpt", default=None, help="run with anchor loss")
    ap.add_argument("--without", default=None, help="run without anchor loss")
    ap.add_argument("--condition", default="basic")
    ap.add_argument("--data-dir", default=None)
    ap.add_argument("--data-name", default=None)
    ap.add_argument("--max-episodes", type=int, default=0)
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    res_root = os.path.join(runs.ROOT, "experiments", "results", *(["quick"] if a.quick else []))
    out = a.out or os.path.join(res_root, "figures")
    os.makedirs(out, exist_ok=True)
    runs_dir = runs.default_runs_dir(a.quick)
    todo = ["distance", "attention", "grasp_points"] if a.figure == "all" else [a.figure]
    if "distance" in todo:
        import json
        res = json.load(open(a.results or os.path.join(res_root, "table1", "table1.json")))
        viz.distance_curves(first_seed_runs(res), os.path.join(out, "distance_curves.png"))
    if "attention" in todo:
        ckpts = [a.without or os.path.join(runs_dir, "no_anchor_loss"),
                 a.with_ckpt or os.path.join(runs_dir, "posa")]
        panels = [attention_panel(c, a.condition) for c in ckpts]
        plot_attention(panels, [f"w/o anchor loss ({panels[0]['label']})",
                                f"with anchor loss ({panels[1]['label']})"],
                       os.path.join(out, "attention.png"))
    if "grasp_points" in todo:
        cfg = runs.experiment_config(a.quick)
        bg, uv, objs = grasp_points(a.data_dir or str(cfg.data.dir),
                                    a.data_name or str(cfg.data.name),
                                    max_episodes=a.max_episodes)
        plot_grasp_points(bg, uv, objs, os.path.join(out, "grasp_points.png"))
    print(f"[figures] wrote {', '.join(todo)} to {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
