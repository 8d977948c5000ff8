"""PosAPolicy: encoders -> anchor maps -> refined DINOv2 tokens -> rectified-flow actions.

Two entry points, both pure functions of a parameter tree (openpi's model contract):
``compute_loss(model, params, batch, rng, ...)`` and ``sample_actions(model, params, obs, rng)``.

Data flow (paper section 3) for a batch of B samples with C cameras:
  f_x    = CLIP-text(instruction)                   [B, Dt]
  f_e    = CLIP-text("gripper")                     [Dt]
  F_I    = CLIP-vision(images).patch_tokens         [B, C, N, Dv]   N = CLIP patch grid
  logits = AnchorHead([f_x, f_e], F_I)              [B, Q, C, N]    Q = 2 (1 without end branch)
  M      = combine(sigmoid(logits)) resized to the DINOv2 grid       [B, C, Nd]
  F_ref  = M * DINOv2(images).patch_tokens          [B, C, Nd, Dd]
  obs    = [proj(F_ref) + camera embedding; proj(f_x); proj(state)]  [B, C*Nd + 2, W]
           (no state token with ``state_token=False``: [B, C*Nd + 1, W])
  v      = FlowTransformer(x_tau, tau, obs)         [B, T, A]

Refine modes (``config.model.refine``): "union" M = 1 - (1 - M_task)(1 - M_end) (default: the
paper's Figure 3 shows a single map M_t covering both the object and the gripper, which is the
union of the two supervised regions; the probabilistic OR keeps gradients to both maps), "max",
"task", "end", and "none" (M = 1: the uniform-perception baseline). With
``vision_backbone="clip"`` (the paper's LIBERO variant) F_ref = M * F_I and no DINOv2 is built.
Gradients of the action loss flow through M into the anchor head (the paper does not stop them).

Position and keypoints (ours, not the paper's; ``experiments``' ablations say what they do):
``position_code`` adds a fixed unit-scale 2-D sin-cos code of each refined token's patch after
the projection of F_ref, so the map M, which multiplies F_DINO, cannot scale it away (the
paper's tokens know their place only through learned embeddings initialised at 0.02).
``keypoints`` adds one token per query and camera read off the anchor logits: the spatial
soft-argmax (u, v) and the peak (Diffusion Policy's spatial-softmax keypoints, here fed by
supervised maps), behind a stop-gradient so that only the anchor loss shapes the maps;
``keypoints_3d`` adds to each the world point of the camera's ray through it on the plane
z = 3 cm and the two cameras' triangulation (``lift_keypoints``, from the calibrated K and pose
the anchor targets are projected with).
``oracle`` (a diagnostic, privileged) adds the target's true grasp point and yaw as a token: the same
policy and recipe with perception solved. ``grasp_head`` predicts that grasp from the
features under the task map (``models.grasp``), supervised by the demo's grasp
(``loss.grasp_weight``), and gives its prediction, with the turn the hand still has to make, to
the flow as one more token, behind a stop-gradient.

Gates (``config.model.refine_gate``): "soft" (the paper's F_ref = M * F_DINO) and two hard
ones, an experiment of ours, not the paper's: "hard" F_ref = 1[M > refine_threshold] * F_DINO and
"hard_relative" F_ref = 1[M > refine_threshold * max(M)] * F_DINO (the max over one camera's
patches, so the cut does not depend on how confident the maps are), so the tokens outside the
maps reach the flow transformer as exact zeros, not at a low weight. Decision: the cut is applied
on the DINOv2 grid (after the resize) and is straight-through (the forward pass uses the 0/1
gate, the backward pass the soft map's gradient), so the action loss still reaches the anchor
head as it does with the soft gate, unless ``refine_stop_gradient`` stops it (then only the
anchor loss shapes the maps). DINOv2's tokens inside the maps are computed over the whole image,
so a hard gate alone does not hide the rest of the scene from them: ``refine_mask_input`` (hard
gates only) also blanks DINOv2's input pixels, patch by patch on its own grid, wherever the gate
is 0, so no refined token sees a patch outside the cut (only the cut itself, drawn from CLIP's
view of the whole image, still depends on it). Decision: the blanked pixels are 0 after the
ImageNet normalisation (its mean colour), the same in every scene.
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import ml_collections

from posa_jax import actions as actions_lib
from posa_jax import anchors, losses
from posa_jax.models.anchor import AnchorHead
from posa_jax.models.flow import FlowTransformer, euler_sample, loop_params, step_times
from posa_jax.models.grasp import GraspHead, grasp_errors, map_moments, pool
from posa_jax.models.text import TextEncoder
from posa_jax.models.vit import CLIP_MEAN, CLIP_STD, IMAGENET_MEAN, IMAGENET_STD, ViT, \
    normalize_images


def _grid(image_size: int, patch: int) -> tuple[int, int]:
    return image_size // patch, image_size // patch


def combine_maps(maps: jnp.ndarray, mode: str) -> jnp.ndarray:
    """maps [B, Q, C, N] in [0, 1] -> [B, C, N] per ``mode`` (module docstring)."""
    task = maps[:, 0]
    end = maps[:, 1] if maps.shape[1] > 1 else None
    if mode == "none":
        return jnp.ones_like(task)
    if mode == "task" or end is None:
        return task
    if mode == "end":
        return end
    if mode == "max":
        return jnp.maximum(task, end)
    if mode == "union":
        return 1.0 - (1.0 - task) * (1.0 - end)
    raise ValueError(f"unknown refine mode {mode!r}")


def gate_maps(weights: jnp.ndarray, gate: str, threshold: float) -> jnp.ndarray:
    """weights [B, C, N] in [0, 1] -> the refine gate [B, C, N] per ``gate`` (module docstring):
    "soft" the weights themselves; "hard" 1[weights > threshold] and "hard_relative"
    1[weights > threshold * max_N(weights)], both with a straight-through gradient (exactly 0
    where the map is at or below the cut)."""
    if gate == "soft":
        return weights
    if gate in ("hard", "hard_relative"):
        cut = threshold * (weights.max(axis=-1, keepdims=True) if gate == "hard_relative"
                           else 1.0)
        hard = (weights > cut).astype(weights.dtype)
        return weights + jax.lax.stop_gradient(hard - weights)
    raise ValueError(f"unknown refine gate {gate!r}")


def mask_patches(x: jnp.ndarray, gate: jnp.ndarray, patch: int) -> jnp.ndarray:
    """x [B, H, W, 3] normalised pixels, gate [B, (H/patch)*(W/patch)] row-major over the patch
    grid -> x with every patch's pixels multiplied by its gate (a 0 gate leaves the patch at 0,
    the normalisation's mean colour, whatever the scene showed there)."""
    n, h, w, ch = x.shape
    gh, gw = h // patch, w // patch
    g = gate.reshape(n, gh, 1, gw, 1, 1).astype(x.dtype)
    return (x.reshape(n, gh, patch, gw, patch, ch) * g).reshape(n, h, w, ch)


def resize_maps(m: jnp.ndarray, src: tuple[int, int], dst: tuple[int, int]) -> jnp.ndarray:
    """[B, C, src_h*src_w] -> [B, C, dst_h*dst_w], bilinear (identity when the grids match)."""
    if src == dst:
        return m
    b, c, _ = m.shape
    out = jax.image.resize(m.reshape(b, c, *src), (b, c, *dst), method="bilinear")
    return out.reshape(b, c, dst[0] * dst[1])


def patch_centres(grid: tuple[int, int]) -> tuple[jnp.ndarray, jnp.ndarray]:
    """(x, y) [gh*gw] of a row-major patch grid's centres in [-1, 1] (x along columns)."""
    gh, gw = grid
    ys, xs = jnp.meshgrid((jnp.arange(gh) + 0.5) / gh * 2 - 1, (jnp.arange(gw) + 0.5) / gw * 2 - 1,
                          indexing="ij")
    return xs.reshape(-1), ys.reshape(-1)


def position_code(grid: tuple[int, int], dim: int) -> jnp.ndarray:
    """Fixed 2-D sin-cos code [gh*gw, dim] of a row-major patch grid, unit amplitude: the first
    half of the channels encode the column, the second the row, each as sin/cos pairs of
    geometric frequencies (1 .. gh/2 cycles over the grid)."""
    gh, gw = grid
    quarter = max(dim // 4, 1)
    freqs = jnp.pi * jnp.exp(jnp.linspace(0.0, jnp.log(max(max(gh, gw) / 2.0, 1.0)), quarter))
    xs, ys = patch_centres(grid)
    ax = xs[:, None] * freqs[None]
    ay = ys[:, None] * freqs[None]
    code = jnp.concatenate([jnp.sin(ax), jnp.cos(ax), jnp.sin(ay), jnp.cos(ay)], -1)
    return jnp.pad(code, ((0, 0), (0, dim - code.shape[-1])))


def keypoints(logits: jnp.ndarray, grid: tuple[int, int]) -> jnp.ndarray:
    """Anchor logits [B, Q, C, N] over a row-major grid -> keypoints [B, Q, C, 3]: the spatial
    soft-argmax (u, v) in [-1, 1] (patch centres; u along columns, v along rows) of
    softmax_N(logits), and the map's peak sigmoid(max logit) (how sure the head is)."""
    xs, ys = patch_centres(grid)
    p = jax.nn.softmax(logits.astype(jnp.float32), axis=-1)
    u = jnp.sum(p * xs, -1)
    v = jnp.sum(p * ys, -1)
    peak = jax.nn.sigmoid(logits.astype(jnp.float32).max(-1))
    return jnp.stack([u, v, peak], -1)


def lift_keypoints(kp: jnp.ndarray, K: jnp.ndarray, pose: jnp.ndarray, size: int,
                   plane_z: float) -> jnp.ndarray:
    """Keypoints [B, Q, C, 3] (u, v in [-1, 1], peak) with the cameras' intrinsics K [B, C, 3, 3]
    and world-from-camera poses [B, C, 4, 4] (OpenCV) -> world points [B, Q, C + 1, 3]: each
    camera's ray through its keypoint cut with the horizontal plane z = ``plane_z``, then the
    midpoint of the closest points of the first two cameras' rays (their triangulation)."""
    uv = (kp[..., :2] + 1.0) * 0.5 * size                                      # pixels
    pix = jnp.concatenate([uv, jnp.ones_like(uv[..., :1])], -1)                # [B,Q,C,3]
    kinv = jnp.linalg.inv(K.astype(jnp.float32))[:, None]                      # [B,1,C,3,3]
    rot, origin = pose[:, None, :, :3, :3], pose[:, None, :, :3, 3]
    d = jnp.einsum("bqcij,bqcj->bqci", rot, jnp.einsum("bqcij,bqcj->bqci", kinv, pix))
    d = d / jnp.linalg.norm(d, axis=-1, keepdims=True)
    dz = jnp.where(jnp.abs(d[..., 2]) < 1e-3, -1e-3, d[..., 2])
    s = jnp.clip((plane_z - origin[..., 2]) / dz, 0.0, 5.0)
    on_plane = origin + s[..., None] * d                                       # [B,Q,C,3]
    o1, o2, d1, d2 = origin[:, :, 0], origin[:, :, 1], d[:, :, 0], d[:, :, 1]
    w = o1 - o2
    b = jnp.sum(d1 * d2, -1)
    e1, e2 = jnp.sum(d1 * w, -1), jnp.sum(d2 * w, -1)
    den = jnp.maximum(1.0 - b * b, 1e-6)
    t1 = jnp.clip((b * e2 - e1) / den, 0.0, 5.0)
    t2 = jnp.clip((e2 - b * e1) / den, 0.0, 5.0)
    tri = 0.5 * (o1 + t1[..., None] * d1 + o2 + t2[..., None] * d2)            # [B,Q,3]
    return jnp.concatenate([on_plane, tri[:, :, None]], axis=2)


# The oracle's privileged grasp point is centred and scaled with the table's extent (metres).
ORACLE_CENTER = (0.46, 0.0, 0.03)
ORACLE_SCALE = (0.2, 0.25, 0.03)


class PosAPolicy(nn.Module):
    """The PosA-VLA policy. ``config`` is the run config (model and loss sections are read);
    ``end_query_tokens`` the tokenized end-effector query (``config.model.end_query``)."""

    config: ml_collections.FrozenConfigDict
    end_query_tokens: tuple[int, ...]
    dtype: Any = jnp.float32

    def setup(self):
        m, lo = self.config.model, self.config.loss
        scan, fused = m.scan_layers, bool(m.get("fused_qkv", False))
        kw = dict(scan=scan, fused_qkv=fused, token_multiple=int(m.get("token_multiple", 0)),
                  dtype=self.dtype)
        self.text = TextEncoder(**m.text, **kw)
        self.clip_vision = ViT(**m.clip_vision, **kw)
        if m.vision_backbone == "dino":
            self.dino = ViT(**m.dino, **kw)
        self.num_queries = 2 if lo.use_end_branch else 1
        self.anchor_head = AnchorHead(m.anchor.dim, m.anchor.num_heads, self.num_queries,
                                      m.anchor.bias_init, dtype=self.dtype)
        w = m.flow.width
        self.visual_proj = nn.Dense(w, dtype=self.dtype)
        self.text_proj = nn.Dense(w, dtype=self.dtype)
        self.state_proj = nn.Dense(w, dtype=self.dtype)
        self.camera_embed = self.param("camera_embed", nn.initializers.normal(0.02),
                                       (m.num_cameras, w))
        q_c = self.num_queries * m.num_cameras
        global_tokens = (1 + int(m.state_token) + q_c * int(m.keypoints) + int(m.oracle)
                         + int(m.grasp_head))  # all but the visual ones
        self.flow = FlowTransformer(actions_lib.chunk_width(m), m.chunk,
                                    global_tokens=global_tokens, **kw, **m.flow)
        if m.keypoints:
            self.keypoint_proj = nn.Dense(w, dtype=self.dtype)
            self.keypoint_embed = self.param("keypoint_embed", nn.initializers.normal(0.02),
                                             (self.num_queries * m.num_cameras, w))
        if m.oracle:
            self.oracle_proj = nn.Dense(w, dtype=self.dtype)
        if m.grasp_head:
            self.grasp_head = GraspHead(m.grasp_hidden, dtype=self.dtype)
            self.grasp_proj = nn.Dense(w, dtype=self.dtype)
        self.log_tau = self.param("log_tau", nn.initializers.constant(lo.log_tau_init), ())

    # -- grids -------------------------------------------------------------------------------
    @property
    def clip_grid(self) -> tuple[int, int]:
        return _grid(self.config.model.image_size, self.config.model.clip_vision.patch_size)

    @property
    def visual_grid(self) -> tuple[int, int]:
        m = self.config.model
        return self.clip_grid if m.vision_backbone == "clip" else _grid(m.image_size,
                                                                        m.dino.patch_size)

    # -- forward pieces ----------------------------------------------------------------------
    def encode(self, images: jnp.ndarray, tokens: jnp.ndarray,
               joint_text: bool = False) -> dict[str, jnp.ndarray]:
        """images uint8 [B, C, H, W, 3], tokens int32 [B, L] -> dict of f_x [B, Dt],
        f_e [Dt], clip_patches [B, C, N, Dv], anchor_logits [B, Q, C, N],
        refined [B, C, Nd, Dd]. ``joint_text`` (inference): the instruction and the
        end-effector query (its ids up to its EOS, padded to L) in one text pass of B + 1
        rows, not two passes (the same f_e to rounding: the causal tower pools at the first
        EOS; in training the batch's rows stay alone, so a data-parallel batch keeps its
        split)."""
        m = self.config.model
        b, c = images.shape[:2]
        flat = images.reshape(b * c, *images.shape[2:])
        f_i = self.clip_vision(normalize_images(flat, CLIP_MEAN, CLIP_STD))["patch_tokens"]
        f_i = f_i.reshape(b, c, *f_i.shape[1:])
        eos, length = m.text.eos_token_id, tokens.shape[1]
        query = end_query_prefix(self.end_query_tokens, eos)
        if joint_text and self.num_queries > 1 and query[-1] == eos and len(query) <= length:
            # after its EOS the row's ids are not read: padded with EOS to the batch's length
            row = jnp.asarray(query + (eos,) * (length - len(query)), tokens.dtype)[None]
            both = self.text(jnp.concatenate([tokens, row]))["embed"]
            f_x, f_e = both[:-1], both[-1]
        else:
            f_x = self.text(tokens)["embed"]
            f_e = self.text(jnp.asarray(query, jnp.int32)[None])["embed"][0]
        queries = f_x[:, None] if self.num_queries == 1 else jnp.stack(
            [f_x, jnp.broadcast_to(f_e, f_x.shape)], axis=1)
        logits = self.anchor_head(queries, f_i)
        weights = combine_maps(jax.nn.sigmoid(logits), m.refine)
        weights = resize_maps(weights, self.clip_grid, self.visual_grid)
        if m.refine_stop_gradient:
            weights = jax.lax.stop_gradient(weights)
        weights = gate_maps(weights, m.refine_gate, m.refine_threshold)
        if m.vision_backbone == "dino":
            x = normalize_images(flat, IMAGENET_MEAN, IMAGENET_STD)
            if m.refine_mask_input:
                x = mask_patches(x, weights.reshape(b * c, -1), m.dino.patch_size)
            f_v = self.dino(x)["patch_tokens"]
            f_v = f_v.reshape(b, c, *f_v.shape[1:])
        else:
            f_v = f_i
        refined = weights[..., None].astype(f_v.dtype) * f_v
        return dict(f_x=f_x, f_e=f_e, clip_patches=f_i, anchor_logits=logits, refined=refined,
                    refine_weights=weights, visual_patches=f_v)

    def observation_tokens(self, images, tokens, state, grasp_pose=None,
                           cams=None, deterministic: bool = True,
                           hand_yaw=None, joint_text: bool = False) -> jnp.ndarray:
        """-> obs tokens [B, S, W] (and the encoder outputs, see ``encode``, which gets
        ``joint_text``); S = C*Nd visual
        + 1 text + 1 state (``state_token``) + Q*C keypoints (``keypoints``) + 1 oracle
        (``oracle``: ``grasp_pose`` [B, 5], required then) + 1 predicted grasp
        (``grasp_head``, which needs ``hand_yaw`` [B], the TCP's yaw; its prediction [B, 5]
        is added to the dict as ``grasp_pred``)."""
        enc = self.encode(images, tokens, joint_text)
        return self._obs_from(enc, state, grasp_pose, cams, deterministic, hand_yaw), enc

    def _obs_from(self, enc, state, grasp_pose=None, cams=None, deterministic=True,
                  hand_yaw=None):
        m = self.config.model
        vis = self.visual_proj(enc["refined"]) + self.camera_embed[None, :, None].astype(
            self.dtype)
        if m.position_code:  # fixed, unit scale, after the gate: M cannot erase it
            vis = vis + position_code(self.visual_grid, vis.shape[-1])[None, None].astype(
                vis.dtype)
        b = vis.shape[0]
        vis = vis.reshape(b, -1, vis.shape[-1])
        parts = [vis, self.text_proj(enc["f_x"])[:, None].astype(vis.dtype)]
        if m.state_token:
            parts.append(self.state_proj(state.astype(jnp.float32))[:, None].astype(vis.dtype))
        if m.keypoints:
            # read off the supervised maps; the anchor loss alone shapes them (stop-gradient)
            kp = keypoints(jax.lax.stop_gradient(enc["anchor_logits"]), self.clip_grid)
            q, c = kp.shape[1], kp.shape[2]
            parts_kp = [kp, jnp.sin(jnp.pi * kp[..., :2]), jnp.cos(jnp.pi * kp[..., :2])]
            if m.keypoints_3d:
                if cams is None:
                    raise ValueError("config.model.keypoints_3d=True needs the cameras: "
                                     "'cam_K' [B, C, 3, 3] and 'cam_pose' [B, C, 4, 4]")
                pts = lift_keypoints(kp, cams[0], cams[1], m.image_size, ORACLE_CENTER[2])
                pts = (pts - jnp.asarray(ORACLE_CENTER)) / jnp.asarray(ORACLE_SCALE)
                enc["keypoint_points"] = pts                                # [B,Q,C+1,3]
                tri = jnp.broadcast_to(pts[:, :, c:], (b, q, c, 3))
                parts_kp += [pts[:, :, :c, :2], tri]
            code = jnp.concatenate(parts_kp, -1).reshape(b, q * c, -1)     # [B, Q*C, F]
            parts.append((self.keypoint_proj(code) + self.keypoint_embed[None]).astype(vis.dtype))
        if m.oracle:
            if grasp_pose is None:
                raise ValueError("config.model.oracle=True needs the privileged 'grasp_pose' "
                                 "[B, 5] input (the target's grasp point in metres, then "
                                 "cos and sin of twice its grasp yaw)")
            g = grasp_units(grasp_pose.astype(jnp.float32))
            g = jnp.concatenate([g[:, :3], g[:, 3:] * float(m.oracle_yaw)], -1)
            parts.append(self.oracle_proj(g)[:, None].astype(vis.dtype))
        if m.grasp_head:
            if hand_yaw is None:
                raise ValueError("config.model.grasp_head=True needs 'hand_yaw' [B], the TCP's "
                                 "top-down yaw (the loader and LearnedPolicy provide it)")
            hand_yaw = hand_yaw.astype(jnp.float32)
            enc["grasp_pred"] = self._grasp(enc, hand_yaw)
            hand_frame = m.grasp_frame == "hand"
            g = jax.lax.stop_gradient(enc["grasp_pred"])
            if not deterministic and m.grasp_teacher:
                # teacher forcing: in training the flow reads the demo's own grasp (in the
                # head's frame, with the noise below), at inference the head's prediction
                if grasp_pose is None:
                    raise ValueError("config.model.grasp_teacher=True trains on the demo's "
                                     "grasp: the batch needs 'grasp_pose' [B, 5]")
                g = grasp_pose.astype(jnp.float32)
                g = grasp_units(relative_grasp(g, hand_yaw) if hand_frame else g)
            if not deterministic:
                g = self._grasp_noise(g)
            # the flow reads the world grasp and the turn still to make (both from the head)
            if hand_frame:   # the head gives the turn
                g = jnp.concatenate([relative_grasp(g, -hand_yaw), g[:, 3:]], -1)
            else:
                g = jnp.concatenate([g, relative_grasp(g, hand_yaw)[:, 3:]], -1)
            parts.append(self.grasp_proj(g)[:, None].astype(vis.dtype))
        return jnp.concatenate(parts, axis=1)

    def _grasp_noise(self, g):
        """Training only: the head's grasp [B, 5] as the flow sees it, with Gaussian noise of
        ``model.grasp_noise_m`` metres on the point and ``grasp_noise_rad`` on the yaw, so the
        flow does not learn to trust the head more than held-out scenes allow (the head fits
        its training scenes better than new ones)."""
        m = self.config.model
        sp, sy = float(m.grasp_noise_m), float(m.grasp_noise_rad)
        if sp <= 0 and sy <= 0:
            return g
        k1, k2 = jax.random.split(self.make_rng("dropout"))
        point = g[:, :3] + sp * jax.random.normal(k1, g[:, :3].shape) / jnp.asarray(
            ORACLE_SCALE)
        turned = relative_grasp(g, -sy * jax.random.normal(k2, g[:, 0].shape))  # yaw + noise
        return jnp.concatenate([point, turned[:, 3:]], -1)

    def _grasp(self, enc, hand_yaw):
        """The grasp head on the CLIP and DINOv2 tokens pooled by the task map, the maps'
        moments and the hand's yaw [B] -> the world grasp [B, 5]."""
        logits = jax.lax.stop_gradient(enc["anchor_logits"][:, 0]).astype(jnp.float32)
        c_all = logits.shape[1]
        sel = list(self.config.model.grasp_cameras) or list(range(c_all))
        logits = logits[:, sel]                             # the cameras the head reads
        p = jax.nn.softmax(logits, axis=-1)                                      # [B, C, N]
        xs, ys = patch_centres(self.clip_grid)
        peak = jax.nn.sigmoid(logits.max(-1))
        mom = map_moments(p, xs, ys)
        b = p.shape[0]
        if "keypoint_points" in enc:  # the lifted points (K-consistent under shifted crops)
            where = jax.lax.stop_gradient(enc["keypoint_points"][:, 0])  # [B, C+1, 3]
            where = where[:, sel + [c_all]].reshape(b, -1)     # theirs and the triangulated
            mom = mom[..., 2:]
        else:
            where = jnp.zeros((b, 0), jnp.float32)
        moments = jnp.concatenate([mom, peak[..., None]], -1).reshape(b, -1)
        moments = jnp.concatenate([moments, where], -1)
        pooled = [pool(p, enc["clip_patches"][:, sel])]
        if self.config.model.vision_backbone == "dino":
            pd = resize_maps(p, self.clip_grid, self.visual_grid)
            pd = pd / jnp.maximum(pd.sum(-1, keepdims=True), 1e-6)
            pooled.append(pool(pd, enc["visual_patches"][:, sel]))
        pooled = jnp.concatenate([x.astype(jnp.float32) for x in pooled], -1)
        hand = jnp.stack([jnp.cos(2 * hand_yaw), jnp.sin(2 * hand_yaw)], -1)
        if self.config.model.grasp_frame in ("hand", "scene"):
            hand = jnp.zeros_like(hand)   # read off the images alone
        return self.grasp_head(pooled, moments, hand)

    def velocity(self, x_tau, tau, obs_tokens, deterministic: bool = True, memory=None):
        """x_tau [B, T, A], tau [B], obs [B, S, W] -> v [B, T, A] float32 (``memory``: the
        flow's observation cache from ``flow_memory``, in place of obs)."""
        return self.flow(x_tau, tau, obs_tokens, deterministic, memory=memory)

    def flow_step_memory(self, memory, taus, key_multiple: int = 1):
        """The flow's step cache (``models.flow``) at the sampler's times taus [N], its keys
        zero-padded to a multiple of ``key_multiple``."""
        return self.flow(None, taus, None, memory=memory, step_memory=True,
                         key_multiple=key_multiple)

    def step_velocity(self, x_tau, step_kv):
        """x_tau [B, T, A] -> v [B, T, A] float32 from one entry of the step cache."""
        return self.flow(x_tau, None, None, step_kv=step_kv)

    def flow_memory(self, obs_tokens):
        """obs [B, S, W] -> the flow transformer's observation keys/values (``models.flow``)."""
        return self.flow(None, None, obs_tokens, memory_only=True)

    def __call__(self, images, tokens, state, x_tau, tau, deterministic: bool = True,
                 grasp_pose=None, cams=None, hand_yaw=None):
        obs, enc = self.observation_tokens(images, tokens, state, grasp_pose, cams,
                                           hand_yaw=hand_yaw)
        return self.velocity(x_tau, tau, obs, deterministic), enc

    def loss_terms(self, batch: dict, z0: jnp.ndarray, tau: jnp.ndarray,
                   deterministic: bool = True) -> dict[str, jnp.ndarray]:
        """Unweighted loss terms for a training batch (keys: ``posa_jax.models.policy.BATCH_KEYS``).

        Returns dict(action, focal, contrastive) scalars plus diagnostics."""
        m, lo = self.config.model, self.config.loss
        obs, enc = self.observation_tokens(batch["images"], batch["tokens"], batch["state"],
                                           batch.get("grasp_pose"),
                                           (batch["cam_K"], batch["cam_pose"]), deterministic,
                                           batch.get("hand_yaw"))
        x_tau, v_target = losses.flow_interpolate(z0, batch["actions"], tau)
        v = self.velocity(x_tau, tau, obs, deterministic)
        action = losses.flow_loss(v, v_target, batch["action_mask"])

        size = m.image_size
        tgt = anchors.anchor_targets(batch["ee_pos"], batch["task_point"], batch["task_valid"],
                                     batch["cam_K"], batch["cam_pose"], (size, size),
                                     self.clip_grid, lo.sigma_task, lo.sigma_end)
        b, q, c, n = enc["anchor_logits"].shape
        maps = [tgt["task"].reshape(b, c, n)]
        valid = [tgt["task_valid"]]
        if q == 2:
            maps.append(tgt["end"].reshape(b, c, n))
            valid.append(tgt["end_valid"])
        maps, valid = jnp.stack(maps, 1), jnp.stack(valid, 1)  # [B,Q,C,N], [B,Q,C]
        logits = enc["anchor_logits"].astype(jnp.float32)
        focal = losses.focal_loss_with_logits(logits, maps, mask=valid[..., None],
                                              gamma=lo.focal_gamma,
                                              reduction=lo.focal_reduction)

        f_i = enc["clip_patches"].astype(jnp.float32).reshape(b, c * n, -1)
        v_obj, obj_ok = anchors.positive_mean(f_i, maps[:, 0].reshape(b, c * n),
                                              lo.pos_threshold)
        f_x = enc["f_x"].astype(jnp.float32)
        if q == 2:
            v_end, end_ok = anchors.positive_mean(f_i, maps[:, 1].reshape(b, c * n),
                                                  lo.pos_threshold)
            f_e = enc["f_e"].astype(jnp.float32)
        else:
            v_end, end_ok = jnp.zeros_like(v_obj), jnp.zeros_like(obj_ok)
            f_e = jnp.zeros_like(f_x[0])
        kp_loss = self.keypoint_loss(logits, batch, q) if lo.keypoint_weight > 0 \
            else jnp.zeros(())
        target = batch.get("grasp_pose")
        if "grasp_pred" in enc and m.grasp_frame == "hand":
            target = relative_grasp(target, batch["hand_yaw"])
        grasp = grasp_errors(enc["grasp_pred"], target, ORACLE_CENTER,
                             ORACLE_SCALE) if "grasp_pred" in enc else {}
        z = losses.contrastive_embeddings(f_x, f_e, v_end, end_ok, v_obj, obj_ok)
        # Rows with neither visual cue carry only f_x; they are left out of the pairs.
        contrastive = losses.contrastive_loss(z, instruction_groups(batch["tokens"]),
                                              self.log_tau, valid=obj_ok | end_ok)
        out = dict(action=action, focal=focal, contrastive=contrastive, keypoint=kp_loss,
                   grasp=grasp.get("loss", jnp.zeros(())), tau=jnp.exp(self.log_tau),
                   obj_positive=obj_ok.mean(), task_valid=valid[:, 0].mean())
        if grasp:
            out.update(grasp_point_cm=grasp["point_cm"], grasp_yaw_deg=grasp["yaw_deg"])
        return out


    def keypoint_loss(self, logits, batch, q: int):
        """Mean |soft-argmax - projected point| (in [-1, 1] image units) of the task map against
        the next gripper event's point and of the end map against the end effector, over the
        cameras where the point is in view (ours, ``config.loss.keypoint_weight``): it sharpens
        the maps exactly where the keypoint tokens read them."""
        size = self.config.model.image_size
        pts = [batch["task_point"]] + ([batch["ee_pos"]] if q == 2 else [])
        ok = [batch["task_valid"]] + ([jnp.ones_like(batch["task_valid"])] if q == 2 else [])
        kp = keypoints(logits, self.clip_grid)[..., :2]                      # [B, Q, C, 2]
        errs, weights = [], []
        for i, (p, valid) in enumerate(zip(pts, ok)):
            uv, _, vis = anchors.project_points(p[:, None], batch["cam_K"], batch["cam_pose"],
                                                (size, size))                # [B, C, 2], [B, C]
            target = uv / size * 2.0 - 1.0
            w = (vis & valid[:, None]).astype(jnp.float32)
            errs.append(jnp.abs(kp[:, i] - target).sum(-1) * w)
            weights.append(w)
        return sum(e.sum() for e in errs) / jnp.maximum(sum(w.sum() for w in weights), 1.0)


BATCH_KEYS = {
    # name: (dtype kind, shape after the batch dim; symbols resolved by ``expected_shapes``)
    "images": ("uint8", ("C", "H", "W", 3)),
    "tokens": ("int32", ("L",)),
    "state": ("float32", ("S",)),
    "actions": ("float32", ("T", "A")),
    "action_mask": ("bool", ("T",)),
    "ee_pos": ("float32", (3,)),
    "task_point": ("float32", (3,)),
    "task_valid": ("bool", ()),
    "cam_K": ("float32", ("C", 3, 3)),
    "cam_pose": ("float32", ("C", 4, 4)),
    "grasp_pose": ("float32", (5,)),   # the oracle's input (privileged); the grasp head's target
    "hand_yaw": ("float32", ()),       # the TCP's yaw (the grasp head reads it)
}
OBS_KEYS = ("images", "tokens", "state")


def required_keys(config, keys) -> tuple[str, ...]:
    """``keys`` less the demo's grasp unless the oracle reads it (``config.model.oracle``) or
    the grasp head learns from it (``config.model.grasp_head``, training keys only), plus the
    cameras when ``config.model.keypoints_3d`` lifts the keypoints."""
    m = config.model
    extra = (("grasp_pose",) if m.oracle else ()) + (
        ("cam_K", "cam_pose") if m.keypoints and m.keypoints_3d
        else ()) + (("hand_yaw",) if m.grasp_head else ())
    keep = {"grasp_pose": m.oracle or m.grasp_head,
            "hand_yaw": m.grasp_head}
    keys = tuple(k for k in keys if keep.get(k, True))
    return keys + tuple(k for k in extra if k not in keys)


def grasp_units(grasp_pose: jnp.ndarray) -> jnp.ndarray:
    """A grasp [B, 5] with its point in metres -> the same with the point centred and scaled by
    ORACLE_CENTER / ORACLE_SCALE: the units of the oracle's token and of the head's output."""
    return jnp.concatenate([(grasp_pose[:, :3] - jnp.asarray(ORACLE_CENTER))
                            / jnp.asarray(ORACLE_SCALE), grasp_pose[:, 3:]], -1)


def relative_grasp(grasp_pose: jnp.ndarray, hand_yaw: jnp.ndarray) -> jnp.ndarray:
    """A grasp [B, 5] (point, cos 2y, sin 2y) and the TCP's yaw [B] -> [B, 5]: the same point,
    and (cos, sin) of 2 (y - hand_yaw), the turn the hand still has to make (what the ee
    actions command)."""
    c, s = grasp_pose[:, 3], grasp_pose[:, 4]
    ch, sh = jnp.cos(2 * hand_yaw), jnp.sin(2 * hand_yaw)
    return jnp.concatenate([grasp_pose[:, :3], jnp.stack([c * ch + s * sh, s * ch - c * sh],
                                                         -1)], -1)


def instruction_groups(tokens: jnp.ndarray) -> jnp.ndarray:
    """tokens [B, L] -> int32 [B]: index of the first row with the same instruction."""
    same = jnp.all(tokens[:, None, :] == tokens[None, :, :], axis=-1)
    return jnp.argmax(same, axis=1).astype(jnp.int32)


def _symbols(config) -> dict[str, int]:
    m = config.model
    return dict(C=m.num_cameras, H=m.image_size, W=m.image_size, S=m.state_dim, T=m.chunk,
                A=actions_lib.chunk_width(m), L=m.text.context_length)


def validate_inputs(config, arrays: dict, keys) -> None:
    """Shape and dtype checks with messages naming the field and the expected value. Shapes
    are static, so this also runs (once, at trace time) inside jit."""
    sym = _symbols(config)
    for key in keys:
        if key not in arrays:
            raise ValueError(f"missing input {key!r}; expected keys {list(keys)}")
        kind, shape = BATCH_KEYS[key]
        x = arrays[key]
        want = tuple(sym.get(s, s) for s in shape)
        got = tuple(x.shape[1:])
        if key == "tokens":
            if len(got) != 1 or got[0] > sym["L"]:
                raise ValueError(f"input 'tokens' has shape {tuple(x.shape)}; expected [B, L] "
                                 f"with L <= text context_length {sym['L']}")
        elif got != want:
            raise ValueError(f"input {key!r} has shape {tuple(x.shape)}; expected [B, "
                             f"{', '.join(map(str, want))}] (from config.model)")
        if kind == "uint8" and x.dtype != jnp.uint8:
            raise ValueError(f"input {key!r} must be uint8 pixels in [0, 255], got {x.dtype}")


def end_query_prefix(tokens, eos_token_id: int) -> tuple[int, ...]:
    """The end-effector query's ids up to its first EOS, the padding after it dropped: the text
    tower is causal and pools at the first EOS, so the embedding is the padded query's, from a
    pass over a few tokens instead of the whole context (77 in CLIP's)."""
    tokens = tuple(int(t) for t in tokens)
    return tokens[:tokens.index(eos_token_id) + 1] if eos_token_id in tokens else tokens


def build_policy(config, end_query_tokens) -> PosAPolicy:
    """The policy module for a run config (compute dtype from ``config.train.compute_dtype``)."""
    dtype = jnp.bfloat16 if config.train.compute_dtype == "bfloat16" else jnp.float32
    frozen = ml_collections.FrozenConfigDict(
        {"model": config.model.to_dict(), "loss": config.loss.to_dict()})
    return PosAPolicy(frozen, tuple(int(t) for t in end_query_tokens), dtype)


def init_params(model: PosAPolicy, rng: jax.Array, batch_size: int = 1):
    """Random parameters from dummy inputs of the configured shapes."""
    sym = _symbols(model.config)
    images = jnp.zeros((batch_size, sym["C"], sym["H"], sym["W"], 3), jnp.uint8)
    tokens = jnp.zeros((batch_size, sym["L"]), jnp.int32)
    state = jnp.zeros((batch_size, sym["S"]), jnp.float32)
    x = jnp.zeros((batch_size, sym["T"], sym["A"]), jnp.float32)
    tau = jnp.zeros((batch_size,), jnp.float32)
    grasp = jnp.zeros((batch_size, 5), jnp.float32) if model.config.model.oracle \
        else None
    cams = (jnp.broadcast_to(jnp.eye(3) * jnp.array([sym["H"], sym["H"], 1.0]),
                             (batch_size, sym["C"], 3, 3)),
            jnp.broadcast_to(jnp.eye(4), (batch_size, sym["C"], 4, 4)))
    hand = jnp.zeros((batch_size,), jnp.float32)
    return model.init(rng, images, tokens, state, x, tau, grasp_pose=grasp,
                      cams=cams, hand_yaw=hand)["params"]


def compute_loss(model: PosAPolicy, params, batch: dict, rng: jax.Array,
                 action_weight: jnp.ndarray | float = 1.0, train: bool = False):
    """L_total = w_action * L_action + lam * (alpha * L_f + (1 - alpha) * L_c).

    ``action_weight`` is 0 during the anchor-only warm-up. The ablation switches
    (``config.loss.use_anchor_loss``, ``use_contrastive``) remove terms from the graph.
    Returns (loss, metrics)."""
    lo = model.config.loss
    validate_inputs(model.config, batch, required_keys(model.config, tuple(BATCH_KEYS)))
    rng_noise, rng_tau, rng_drop = jax.random.split(rng, 3)
    actions = batch["actions"]
    z0 = jax.random.normal(rng_noise, actions.shape, jnp.float32)
    tau = losses.sample_flow_time(rng_tau, actions.shape[:1], lo.flow_beta_a, lo.flow_beta_b,
                                  lo.flow_t_min, lo.flow_t_max, mirror=lo.flow_time_mirror)
    terms = model.apply({"params": params}, batch, z0, tau, not train,
                        method=PosAPolicy.loss_terms, rngs={"dropout": rng_drop})
    contrastive = terms["contrastive"] if lo.use_contrastive else jnp.zeros(())
    anchor = losses.anchor_loss(terms["focal"], contrastive, lo.alpha) if lo.use_anchor_loss \
        else jnp.zeros(())
    anchor = anchor + lo.keypoint_weight * terms["keypoint"]
    loss = losses.total_loss(action_weight * terms["action"], anchor, lo.lam) + \
        lo.grasp_weight * terms["grasp"]
    metrics = dict(terms, anchor=anchor, loss=loss)
    return loss, metrics


def sample_actions(model: PosAPolicy, params, obs: dict, rng: jax.Array,
                   num_steps: int | None = None, return_encoding: bool = False,
                   unroll: bool = False, cache_memory: bool = True,
                   known: jnp.ndarray | None = None, weights: jnp.ndarray | None = None,
                   cache_steps: bool = True, key_multiple: int = 1):
    """obs {images uint8 [B,C,H,W,3], tokens int32 [B,L], state f32 [B,S]} -> actions [B,T,A]
    (normalised units) by ``num_steps`` Euler steps (default ``config.loss.flow_steps``),
    unrolled into straight-line code with ``unroll`` (``euler_sample``). ``cache_memory``: the
    observation's cross-attention keys/values computed once, not at every step (same numbers);
    with ``cache_steps`` too, the time token's at every step, before the loop (the flow's step
    cache: fewer kernels a step, same numbers; without adaLN), its keys zero-padded to a
    multiple of ``key_multiple`` before the loop (masked: the same numbers to rounding).
    ``known`` [B,T,A] (normalised) with ``weights`` broadcastable to it: inpainting, the
    weight-1 entries pinned to ``known`` (``euler_sample``).
    With ``return_encoding``: (actions, the ``encode`` dict), e.g. for the anchor maps."""
    validate_inputs(model.config, obs, required_keys(model.config, OBS_KEYS))
    m = model.config.model
    steps = num_steps or model.config.loss.flow_steps
    variables = {"params": params}
    cams = (obs["cam_K"], obs["cam_pose"]) if "cam_K" in obs else None
    obs_tokens, enc = model.apply(variables, obs["images"], obs["tokens"], obs["state"],
                                  obs.get("grasp_pose"), cams, True, obs.get("hand_yaw"),
                                  joint_text=True, method=PosAPolicy.observation_tokens)
    z0 = jax.random.normal(rng, (obs["state"].shape[0], m.chunk, actions_lib.chunk_width(m)),
                           jnp.float32)

    cache_memory = cache_memory and not m.flow.adaln  # adaLN reads obs tokens
    memory = model.apply(variables, obs_tokens, method=PosAPolicy.flow_memory) \
        if cache_memory else None

    indexed = cache_memory and cache_steps
    # the flow's matmul weights cast to the compute dtype once, not at every step: same numbers
    variables = {"params": {**params, "flow": loop_params(params["flow"], model.dtype,
                                                          bool(m.get("fused_qkv", False)))}}
    if indexed:
        step_mem = model.apply(variables, memory, step_times(steps), key_multiple,
                               method=PosAPolicy.flow_step_memory)

        def velocity(x, tau, k):
            kv = jax.tree.map(lambda a: jax.lax.dynamic_index_in_dim(a, k, keepdims=False),
                              step_mem)
            return model.apply(variables, x, kv, method=PosAPolicy.step_velocity)
    else:
        def velocity(x, tau):
            return model.apply(variables, x, tau, None if cache_memory else obs_tokens,
                               memory=memory, method=PosAPolicy.velocity)

    actions = euler_sample(velocity, z0, steps, unroll, known, weights, indexed=indexed)
    return (actions, enc) if return_encoding else actions
