"""PosAPolicy and the train step on the `tiny` config: compile once, overfit, ablations, errors."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from posa_jax import anchors
from posa_jax.config import validate_config
from posa_jax.models import policy as P
from posa_jax.tokenizer import ByteTokenizer
from posa_jax.jit import nn_jit
from posa_jax.training import init_train_state, make_optimizer, make_train_step
from tests.synthetic import load_config, make_batch


def policy_of(config):
    tok = ByteTokenizer(config.model.text.context_length)
    return P.build_policy(config, tok(config.model.end_query)[0])


def build(config):
    model = policy_of(config)
    params = P.init_params(model, jax.random.key(config.seed))
    return model, params


@pytest.fixture(scope="module")
def tiny():
    config = load_config("tiny")
    validate_config(config)
    model, params = build(config)
    batch = {k: jnp.asarray(v) for k, v in make_batch(8, config.model.image_size).items()}
    return config, model, params, batch


def grads_of(model, params, batch, action_weight=1.0):
    fn = lambda p: P.compute_loss(model, p, batch, jax.random.key(1), action_weight)[0]
    return jax.grad(fn)(params)


def tree_abs_max(tree):
    return max(float(jnp.abs(x).max()) for x in jax.tree.leaves(tree))


def test_overfit_compiles_once_and_anchor_peaks_on_target(tiny):
    config, model, params, batch = tiny
    tx = make_optimizer(config.optim, params)
    step = nn_jit(make_train_step(model, config, tx))
    state = init_train_state(params, tx, jax.random.key(0))
    losses = []
    for _ in range(200):
        state, metrics = step(state, batch)
        losses.append(float(metrics["loss"]))
    assert step._cache_size() == 1, "the train step recompiled"
    assert np.isfinite(losses).all()
    first, last = np.mean(losses[:5]), np.mean(losses[-5:])
    assert last <= 0.5 * first, (first, last)

    enc = model.apply({"params": state.params}, batch["images"], batch["tokens"],
                      method=P.PosAPolicy.encode)
    gh, gw = model.clip_grid
    pred = np.asarray(enc["anchor_logits"][:, 0]).reshape(8, 2, gh, gw)
    uv, _, ok = anchors.project_points(batch["task_point"][:, None], batch["cam_K"],
                                       batch["cam_pose"], (32, 32))
    patch = config.model.image_size / gh
    for i in range(8):
        for c in range(2):
            assert bool(ok[i, c])
            r, col = np.unravel_index(np.argmax(pred[i, c]), (gh, gw))
            tr, tc = int(uv[i, c, 1] // patch), int(uv[i, c, 0] // patch)
            assert max(abs(r - tr), abs(col - tc)) <= 1, (i, c, (r, col), (tr, tc))


def test_warmup_stage_zeroes_action_gradients(tiny):
    config, model, params, batch = tiny
    g = grads_of(model, params, batch, action_weight=0.0)
    assert tree_abs_max(g["flow"]) == 0.0
    assert tree_abs_max(g["anchor_head"]) > 0.0


def test_no_anchor_loss_removes_its_gradient(tiny):
    config, _, params, batch = tiny
    cfg = config.copy_and_resolve_references()
    cfg.loss.use_anchor_loss = False
    model, _ = build(cfg)
    g = grads_of(model, params, batch, action_weight=0.0)
    assert tree_abs_max(g) == 0.0  # nothing but the anchor loss was left
    cfg.model.refine = "none"      # the uniform-perception baseline
    model, _ = build(cfg)
    g = grads_of(model, params, batch)
    assert tree_abs_max(g["anchor_head"]) == 0.0 and tree_abs_max(g["flow"]) > 0.0


def test_hard_gate_zeroes_tokens_outside_the_maps(tiny):
    """``refine_gate="hard"``: the refined tokens are F_DINO where the combined map is above the
    threshold and exact zeros elsewhere; the gate's gradient is the soft map's
    (straight-through), so the action loss alone still trains the anchor head."""
    config, model, params, batch = tiny
    enc = lambda m: m.apply({"params": params}, batch["images"][:2], batch["tokens"][:2],
                            method=P.PosAPolicy.encode)
    soft = enc(model)
    w = np.asarray(soft["refine_weights"])
    cfg = config.copy_and_resolve_references()
    cfg.model.refine_gate, cfg.model.refine_threshold = "hard", float(np.median(w))
    cfg.loss.use_anchor_loss = False
    validate_config(cfg)
    hard_model, _ = build(cfg)
    hard = enc(hard_model)
    keep = w > cfg.model.refine_threshold
    assert 0 < keep.sum() < keep.size
    f_dino = np.asarray(soft["refined"]) / w[..., None]
    refined = np.asarray(hard["refined"])
    assert np.all(refined[~keep] == 0.0)
    np.testing.assert_allclose(refined[keep], f_dino[keep], rtol=1e-5, atol=1e-6)
    assert tree_abs_max(grads_of(hard_model, params, batch)["anchor_head"]) > 0.0
    cfg.model.refine_stop_gradient = True   # now only the (disabled) anchor loss reaches them
    assert tree_abs_max(grads_of(build(cfg)[0], params, batch)["anchor_head"]) == 0.0
    c = jnp.arange(6.0).reshape(1, 2, 3)
    g = jax.grad(lambda x: (P.gate_maps(x, "hard", 0.5) * c).sum())(jnp.full((1, 2, 3), 0.3))
    np.testing.assert_array_equal(g, c)
    m = jnp.asarray([[[0.1, 0.2, 0.3], [0.02, 0.05, 0.011]]])   # per camera: cut at half its max
    np.testing.assert_array_equal(P.gate_maps(m, "hard_relative", 0.5), [[[0, 1, 1], [0, 1, 0]]])


def test_masked_input_hides_the_patches_outside_the_cut(tiny):
    """``refine_mask_input``: DINOv2 sees only the kept patches, so redrawing the pixels of a
    patch outside the cut (with the cut unchanged) leaves every refined token exactly as it was,
    while without the mask DINOv2's attention carries the change into the kept tokens."""
    config, _, params, batch = tiny
    cfg = config.copy_and_resolve_references()
    cfg.model.refine_gate, cfg.model.refine_threshold = "hard_relative", 0.99
    validate_config(cfg)
    plain = build(cfg)[0]
    cfg.model.refine_mask_input = True
    validate_config(cfg)
    masked = build(cfg)[0]
    images = np.asarray(batch["images"][:1])
    enc = lambda m, im: m.apply({"params": params}, jnp.asarray(im), batch["tokens"][:1],
                                method=P.PosAPolicy.encode)
    before = enc(masked, images)
    gate = np.asarray(before["refine_weights"])[0, 0]          # camera 0 [Nd]
    p = cfg.model.dino.patch_size
    gw = cfg.model.image_size // p
    out = int(np.flatnonzero(gate == 0)[0])
    r, c = divmod(out, gw)
    changed = images.copy()
    patch = changed[0, 0, r * p:(r + 1) * p, c * p:(c + 1) * p]
    patch[...] = 255 - patch                                   # a patch outside the cut
    after = enc(masked, changed)
    np.testing.assert_array_equal(after["refine_weights"], before["refine_weights"])
    np.testing.assert_array_equal(after["refined"], before["refined"])
    kept = gate > 0
    plain_change = np.asarray(enc(plain, changed)["refined"] - enc(plain, images)["refined"])
    assert np.abs(plain_change[0, 0, kept]).max() > 1e-4
    x = jnp.arange(2 * 4 * 4 * 3, dtype=jnp.float32).reshape(2, 4, 4, 3)
    g = jnp.asarray([[1.0, 0.0, 0.0, 1.0], [0.0, 0.0, 0.0, 0.0]])
    y = np.asarray(P.mask_patches(x, g, 2))
    np.testing.assert_array_equal(y[0, :2, :2], x[0, :2, :2])
    np.testing.assert_array_equal(y[0, 2:, 2:], x[0, 2:, 2:])
    assert np.all(y[0, :2, 2:] == 0) and np.all(y[0, 2:, :2] == 0) and np.all(y[1] == 0)


def test_no_contrastive_leaves_temperature_untouched(tiny):
    config, model, params, batch = tiny
    assert float(jnp.abs(grads_of(model, params, batch)["log_tau"])) > 0.0
    cfg = config.copy_and_resolve_references()
    cfg.loss.use_contrastive = False
    model, _ = build(cfg)
    assert float(jnp.abs(grads_of(model, params, batch)["log_tau"])) == 0.0


def test_no_end_branch_has_one_query(tiny):
    config, _, _, batch = tiny
    cfg = config.copy_and_resolve_references()
    cfg.loss.use_end_branch = False
    model, params = build(cfg)
    assert params["anchor_head"]["scale"].shape == (1,)
    loss, metrics = P.compute_loss(model, params, batch, jax.random.key(0))
    assert np.isfinite(float(loss))


def test_freeze_keeps_module_fixed(tiny):
    """Freezing lives in the optimizer alone (the train step applies whatever it returns), so
    two of its updates on gradients of ones, the first at the warm-up's lr of 0, show it."""
    import optax
    config, _, params, _ = tiny
    cfg = config.copy_and_resolve_references()
    cfg.optim.freeze = "dino,text"
    tx = make_optimizer(cfg.optim, params)
    grads = jax.tree.map(jnp.ones_like, params)
    new, opt_state = params, tx.init(params)
    for _ in range(2):
        updates, opt_state = tx.update(grads, opt_state, new)
        new = optax.apply_updates(new, updates)
    for name in ("dino", "text"):
        same = jax.tree.map(lambda a, b: bool(jnp.all(a == b)), params[name], new[name])
        assert all(jax.tree.leaves(same)), name
    assert tree_abs_max(jax.tree.map(jnp.subtract, params["flow"], new["flow"])) > 0
    cfg.optim.freeze = "dinov2"
    with pytest.raises(ValueError, match="dinov2"):
        make_optimizer(cfg.optim, params)


def test_flat_optimizer_matches_the_per_leaf_one(tiny):
    """``optim.flat`` (the clip and AdamW on one raveled vector, off by default) gives the per-leaf
    optimizer's updates to float rounding, with and without frozen modules; its state is a
    few vectors, not a tree of hundreds of leaves. The flat EMA step is the per-leaf formula."""
    import optax
    from posa_jax.training import ema_update, grad_norm
    config, _, params, _ = tiny
    rng = np.random.default_rng(0)
    grads = jax.tree.map(lambda p: jnp.asarray(rng.normal(size=p.shape), p.dtype), params)
    for freeze in ("", "dino"):
        cfg = config.copy_and_resolve_references()
        cfg.optim.freeze, cfg.optim.warmup_steps = freeze, 0
        out = []
        for flat in (False, True):
            cfg.optim.flat = flat
            tx = make_optimizer(cfg.optim, params)
            state = tx.init(params)
            step = jax.jit(lambda g, s, p, tx=tx: tx.update(g, s, p))
            new = params
            for _ in range(3):
                updates, state = step(grads, state, new)
                new = optax.apply_updates(new, updates)
            out.append((new, len(jax.tree.leaves(state))))
        (ref, leaves_ref), (got, leaves_flat) = out
        assert leaves_flat < 10 < leaves_ref
        for a, b in zip(jax.tree.leaves(ref), jax.tree.leaves(got)):
            np.testing.assert_allclose(b, a, rtol=1e-5, atol=1e-6)
    for flat in (True, False):
        np.testing.assert_allclose(grad_norm(grads, flat), optax.tree.norm(grads), rtol=1e-5)
    step = jnp.asarray(7)
    d = min(0.999, 8 / 17)
    want = jax.tree.map(lambda e, p: d * e + (1 - d) * p, grads, params)
    for a, b in zip(jax.tree.leaves(want), jax.tree.leaves(ema_update(grads, params, 0.999,
                                                                      step))):
        np.testing.assert_allclose(b, a, rtol=1e-6, atol=1e-7)


def test_bf16_compute_and_sampling(tiny):
    config, _, params, batch = tiny
    cfg = config.copy_and_resolve_references()
    cfg.train.compute_dtype = "bfloat16"
    model, _ = build(cfg)
    loss, _ = P.compute_loss(model, params, batch, jax.random.key(0))
    assert np.isfinite(float(loss))
    obs = {k: batch[k][:2] for k in P.OBS_KEYS}
    acts = nn_jit(lambda p, o, r: P.sample_actions(model, p, o, r))(params, obs,
                                                                   jax.random.key(3))
    assert acts.shape == (2, 30, 17) and bool(jnp.isfinite(acts).all())


def test_memory_cache_gives_the_same_actions(tiny):
    """The observation-memory cache (the default) changes the program, not the numbers: the
    same chunk as the loop over the uncached velocity (fp32), also with the step cache's keys
    padded to a multiple of 64. The unrolled sampler is checked at the flow level
    (tests/test_flow.py)."""
    _, model, params, batch = tiny
    obs = {k: batch[k][:2] for k in P.OBS_KEYS}
    key = jax.random.key(4)
    ref = P.sample_actions(model, params, obs, key, cache_memory=False)
    np.testing.assert_allclose(P.sample_actions(model, params, obs, key), ref, atol=1e-5)
    np.testing.assert_allclose(P.sample_actions(model, params, obs, key, key_multiple=64), ref,
                               atol=1e-5)


def test_no_state_token(tiny):
    """``state_token=False`` drops the state from the flow's memory (one token and one memory
    position fewer), so the sampled chunk no longer depends on the state; with it, it does."""
    config, model, params, batch = tiny
    cfg = config.copy_and_resolve_references()
    cfg.model.state_token = False
    blind, blind_params = build(cfg)
    assert "state_proj" not in blind_params
    assert blind_params["flow"]["memory_pos"].shape[0] == params["flow"]["memory_pos"].shape[0] - 1
    obs = {k: batch[k][:2] for k in P.OBS_KEYS}
    moved = dict(obs, state=obs["state"] + 1.0)
    key = jax.random.key(5)
    np.testing.assert_array_equal(P.sample_actions(blind, blind_params, obs, key),
                                  P.sample_actions(blind, blind_params, moved, key))
    assert not np.allclose(P.sample_actions(model, params, obs, key),
                           P.sample_actions(model, params, moved, key))
    assert np.isfinite(float(P.compute_loss(blind, blind_params, batch, jax.random.key(0))[0]))


def test_bad_inputs_name_the_field(tiny):
    config, model, params, batch = tiny
    obs = {k: batch[k][:1] for k in P.OBS_KEYS}
    bad = dict(obs, images=jnp.zeros((1, 2, 24, 32, 3), jnp.uint8))
    with pytest.raises(ValueError, match="'images'.*expected \\[B, 2, 32, 32, 3\\]"):
        P.sample_actions(model, params, bad, jax.random.key(0))
    bad = dict(obs, images=obs["images"].astype(jnp.float32))
    with pytest.raises(ValueError, match="'images' must be uint8"):
        P.sample_actions(model, params, bad, jax.random.key(0))
    bad = dict(obs, state=jnp.zeros((1, 16)))
    with pytest.raises(ValueError, match="'state'.*expected \\[B, 17\\]"):
        P.sample_actions(model, params, bad, jax.random.key(0))
    with pytest.raises(ValueError, match="context_length"):
        ByteTokenizer(config.model.text.context_length)("pick up " * 20)
    cfg = config.copy_and_resolve_references()
    cfg.train.batchsize = 4
    with pytest.raises(ValueError, match="unknown config key 'train.batchsize'.*batch_size"):
        validate_config(cfg)
    cfg = config.copy_and_resolve_references()
    cfg.model.refine = "both"
    with pytest.raises(ValueError, match="refine"):
        validate_config(cfg)
    cfg = config.copy_and_resolve_references()
    cfg.model.refine_gate = "binary"
    with pytest.raises(ValueError, match="refine_gate='binary'.*soft"):
        validate_config(cfg)
    cfg = config.copy_and_resolve_references()
    cfg.model.refine_mask_input = True      # the soft gate has no cut to mask outside
    with pytest.raises(ValueError, match="refine_mask_input=True.*refine_gate to 'hard'"):
        validate_config(cfg)
    cfg = config.copy_and_resolve_references()
    cfg.model.refine_threshold = 1.0
    with pytest.raises(ValueError, match="refine_threshold=1.0.*between 0 and 1"):
        validate_config(cfg)
    cfg = config.copy_and_resolve_references()
    cfg.model.chunk_step_stats, cfg.model.relative_actions = True, False
    with pytest.raises(ValueError, match="chunk_step_stats=True.*relative_actions=True"):
        validate_config(cfg)


def test_paper_config_policy_call_cpu():
    """The paper configuration (CLIP-B/16 + DINOv2-B/14 at 224 px) builds and its batch-1 call
    traces end to end with the expected shapes (``jax.eval_shape``: nothing is compiled; the
    call itself is compiled, run and timed on the GPU by experiments/bench_policy.py)."""
    config = load_config("paper")
    validate_config(config)
    model = P.build_policy(config, [49406, 15, 49407])
    shapes = jax.eval_shape(lambda r: P.init_params(model, r), jax.random.key(0))
    n = sum(x.size for x in jax.tree.leaves(shapes))
    assert 200e6 < n < 280e6, n  # CLIP-B/16 (150M) + DINOv2-B (86M) + heads
    obs = dict(images=jax.ShapeDtypeStruct((1, 2, 224, 224, 3), jnp.uint8),
               tokens=jax.ShapeDtypeStruct((1, 77), jnp.int32),
               state=jax.ShapeDtypeStruct((1, 17), jnp.float32))
    acts = jax.eval_shape(lambda p, o: P.sample_actions(model, p, o, jax.random.key(1)),
                          shapes, obs)
    assert acts.shape == (1, 30, 17) and acts.dtype == jnp.float32
    assert model.clip_grid == (14, 14) and model.visual_grid == (16, 16)


def test_grasp_recipe_switches(tiny):
    """The switches of configs/cpu_grasp.py on the tiny model: ee chunks [B, 30, 5], keypoint and
    oracle tokens in the memory, adaLN-Zero (a zero-initialised modulation: at init the
    blocks' outputs equal the plain ones'), the keypoint loss; the oracle's chunk depends on its
    privileged grasp pose; an oracle without one is refused with the field named."""
    config, _, _, batch = tiny
    cfg = config.copy_and_resolve_references()
    cfg.model.action_mode, cfg.model.keypoints, cfg.model.position_code = "ee", True, True
    cfg.model.oracle, cfg.model.flow.adaln, cfg.loss.keypoint_weight = True, True, 1.0
    validate_config(cfg)
    model, params = build(cfg)
    assert params["flow"]["head"]["kernel"].shape[-1] == 5
    # memory: 2 cameras x 16 tokens + text + state + 2 queries x 2 cameras + oracle
    assert params["flow"]["memory_pos"].shape[0] == 1 + 32 + 1 + 1 + 4 + 1
    assert not np.any(np.asarray(params["flow"]["block0"]["adaln"]["kernel"]))
    grasp = jnp.asarray(np.random.default_rng(0).normal(size=(8, 5)), jnp.float32)
    b = dict(batch, actions=batch["actions"][..., :5], grasp_pose=grasp)
    loss, metrics = P.compute_loss(model, params, b, jax.random.key(0))
    assert np.isfinite(float(loss)) and float(metrics["keypoint"]) > 0
    obs = {k: b[k][:2] for k in P.OBS_KEYS + ("grasp_pose",)}
    key = jax.random.key(3)
    out = P.sample_actions(model, params, obs, key)
    assert out.shape == (2, 30, 5)
    trained = jax.tree.map(lambda x: x + 0.05, params)   # non-zero modulation and head
    moved = dict(obs, grasp_pose=obs["grasp_pose"] + 1.0)
    assert not np.allclose(P.sample_actions(model, trained, obs, key),
                           P.sample_actions(model, trained, moved, key))
    with pytest.raises(ValueError, match="missing input 'grasp_pose'|grasp_pose"):
        P.sample_actions(model, params, {k: obs[k] for k in P.OBS_KEYS}, key)


def test_grasp_head_predicts_the_grasp_and_feeds_the_flow(tiny):
    """``model.grasp_head``: the head's loss trains it toward the demo's grasp (a step down its
    gradient lowers it; the point error in cm and yaw error in degrees are reported); its token
    is in the memory; inference needs the hand's yaw, not the grasp; the action loss's gradient
    does not reach the head (stop-gradient), the grasp loss's does."""
    from posa_jax.models.grasp import grasp_errors, map_moments
    config, _, _, batch = tiny
    cfg = config.copy_and_resolve_references()
    cfg.model.grasp_head = True
    validate_config(cfg)
    model, params = build(cfg)
    # memory: time + 2 cameras x 16 tokens + text + state + predicted grasp
    assert params["flow"]["memory_pos"].shape[0] == 1 + 32 + 1 + 1 + 1
    rng = np.random.default_rng(0)
    yaw = rng.uniform(-np.pi / 2, np.pi / 2, 8)
    grasp = np.concatenate([rng.normal([0.46, 0.0, 0.03], [0.1, 0.1, 0.01], (8, 3)),
                            np.stack([np.cos(2 * yaw), np.sin(2 * yaw)], -1)], -1)
    b = dict(batch, grasp_pose=jnp.asarray(grasp, jnp.float32),
             hand_yaw=jnp.asarray(rng.uniform(-np.pi, np.pi, 8), jnp.float32))

    @nn_jit
    def terms(p):
        """The grasp loss and the gradients of the action and the grasp losses (one compile)."""
        def term(name):
            return lambda q: P.compute_loss(model, q, b, jax.random.key(0))[1][name]
        m = P.compute_loss(model, p, b, jax.random.key(0))[1]
        return m, jax.grad(term("action"))(p), jax.grad(term("grasp"))(p)
    metrics, g_action, g_grasp = terms(params)
    assert float(metrics["grasp"]) > 0 and "grasp_yaw_deg" in metrics
    # the action loss does not reach the head (stop-gradient), the grasp loss does
    assert tree_abs_max(g_action["grasp_head"]) == 0.0 and tree_abs_max(g_grasp["grasp_head"]) > 0
    # a small step of the head down its loss's gradient lowers that loss
    norm = np.sqrt(sum(float(jnp.sum(x * x)) for x in jax.tree.leaves(g_grasp["grasp_head"])))
    stepped = dict(params, grasp_head=jax.tree.map(lambda w, g: w - 0.05 * g / norm,
                                                   params["grasp_head"], g_grasp["grasp_head"]))
    assert float(terms(stepped)[0]["grasp"]) < float(metrics["grasp"])
    obs = {k: b[k][:2] for k in P.OBS_KEYS + ("hand_yaw",)}
    assert P.sample_actions(model, params, obs, jax.random.key(3)).shape[:2] == (2, 30)
    with pytest.raises(ValueError, match="missing input 'hand_yaw'"):
        P.sample_actions(model, params, {k: obs[k] for k in P.OBS_KEYS}, jax.random.key(3))
    # closed-form pieces: moments of a two-point distribution; the yaw error folds by pi
    xs, ys = jnp.array([-1.0, 1.0]), jnp.array([0.0, 0.0])
    np.testing.assert_allclose(map_moments(jnp.array([0.5, 0.5]), xs, ys), [0, 0, 1, 0, 0],
                               atol=1e-6)
    t = jnp.array([[0.46, 0.0, 0.03, np.cos(2 * 1.5), np.sin(2 * 1.5)]], jnp.float32)
    p = jnp.array([[0.0, 0.0, 0.0, np.cos(2 * -1.5), np.sin(2 * -1.5)]], jnp.float32)
    e = grasp_errors(p, t, P.ORACLE_CENTER, P.ORACLE_SCALE)
    np.testing.assert_allclose(float(e["yaw_deg"]), np.degrees(np.pi - 3.0), atol=1e-3)
    np.testing.assert_allclose(float(e["point_cm"]), 0.0, atol=1e-4)
    # the turn still to make: a hand already at the grasp yaw needs none
    rel = P.relative_grasp(t, jnp.array([1.5 - np.pi]))
    np.testing.assert_allclose(rel[0, 3:], [1.0, 0.0], atol=1e-5)
    np.testing.assert_allclose(rel[0, :3], t[0, :3])


def _with_head(config):
    cfg = config.copy_and_resolve_references()
    cfg.model.grasp_head = True
    return cfg


def test_grasp_frames(tiny):
    """``model.grasp_frame``: the "world" head reads the hand's yaw, the "hand" head (the turn
    still to make) reads the images alone; both give the flow the world yaw and the turn,
    consistent with each other; "scene" (the world yaw from the images alone) with
    ``grasp_cameras=(0,)`` pools the head camera's features only; unknown frames and camera
    indices are refused."""
    config, _, _, batch = tiny
    preds = {}
    for frame in ("world", "hand"):
        cfg = config.copy_and_resolve_references()
        cfg.model.grasp_head, cfg.model.grasp_frame = True, frame
        validate_config(cfg)
        model, params = build(cfg)

        def head(h):
            _, enc = model.apply({"params": params}, batch["images"], batch["tokens"],
                                 batch["state"], None, (batch["cam_K"], batch["cam_pose"]),
                                 True, jnp.full((8,), h, jnp.float32),
                                 method=P.PosAPolicy.observation_tokens)
            return np.asarray(enc["grasp_pred"])
        preds[frame] = (head(0.3), head(-1.1))
    assert not np.allclose(*preds["world"])
    np.testing.assert_array_equal(*preds["hand"])
    # "scene" with grasp_cameras=(0,): the head camera's features, not the hand's yaw
    cfg = config.copy_and_resolve_references()
    cfg.model.grasp_head, cfg.model.grasp_frame, cfg.model.grasp_cameras = True, "scene", (0,)
    validate_config(cfg)
    model, params = build(cfg)
    one_cam = params["grasp_head"]["LayerNorm_0"]["scale"].shape[0]
    _, both = build(_with_head(config))
    assert one_cam < both["grasp_head"]["LayerNorm_0"]["scale"].shape[0]   # reads fewer features

    def scene_head(images, h):
        _, enc = model.apply({"params": params}, images, batch["tokens"], batch["state"], None,
                             (batch["cam_K"], batch["cam_pose"]), True,
                             jnp.full((8,), h, jnp.float32),
                             method=P.PosAPolicy.observation_tokens)
        return np.asarray(enc["grasp_pred"])
    np.testing.assert_array_equal(scene_head(batch["images"], 0.3),
                                  scene_head(batch["images"], -1.1))
    g = jnp.array([[0.4, 0.1, 0.03, np.cos(2 * 0.7), np.sin(2 * 0.7)]], jnp.float32)
    turn = P.relative_grasp(g, jnp.array([0.2]))                 # 0.5 still to turn
    np.testing.assert_allclose(P.relative_grasp(turn, -jnp.array([0.2])), g, atol=1e-6)
    bad = config.copy_and_resolve_references()
    bad.model.grasp_cameras = (2,)
    with pytest.raises(ValueError, match=r"grasp_cameras=\(2,\): distinct camera indices"):
        validate_config(bad)
    bad = config.copy_and_resolve_references()
    bad.model.grasp_frame = "camera"
    with pytest.raises(ValueError, match="grasp_frame='camera'; valid: 'world', 'hand', 'scene'"):
        validate_config(bad)


def test_grasp_teacher_feeds_the_demo_grasp_in_training_only(tiny):
    """``model.grasp_teacher``: in training (deterministic=False) the flow's grasp token is
    the demo's grasp, whatever the head says; at inference it is the head's prediction."""
    config, _, _, batch = tiny
    for frame in ("world", "hand"):
        cfg = config.copy_and_resolve_references()
        cfg.model.grasp_head, cfg.model.grasp_frame, cfg.model.grasp_teacher = True, frame, True
        validate_config(cfg)
        model, params = build(cfg)
        g1 = jnp.tile(jnp.array([[0.4, 0.1, 0.03, np.cos(1.4), np.sin(1.4)]], jnp.float32),
                      (8, 1))
        g2 = g1.at[:, 0].add(0.05)

        def token(g, deterministic):
            obs, _ = model.apply({"params": params}, batch["images"], batch["tokens"],
                                 batch["state"], g, (batch["cam_K"], batch["cam_pose"]),
                                 deterministic, jnp.full((8,), 0.3, jnp.float32),
                                 method=P.PosAPolicy.observation_tokens,
                                 rngs={"dropout": jax.random.PRNGKey(0)})
            return np.asarray(obs[:, -1])
        assert not np.allclose(token(g1, False), token(g2, False))   # the demo's grasp
        np.testing.assert_array_equal(token(g1, True), token(g2, True))  # the head's
    with pytest.raises(ValueError, match="grasp_teacher=True trains on the demo's grasp"):
        model.apply({"params": params}, batch["images"], batch["tokens"], batch["state"], None,
                    (batch["cam_K"], batch["cam_pose"]), False, jnp.zeros((8,), jnp.float32),
                    method=P.PosAPolicy.observation_tokens,
                    rngs={"dropout": jax.random.PRNGKey(0)})



def test_scanned_layers_keep_the_parameter_tree(tiny):
    """``model.scan_layers`` reaches every transformer of the policy and leaves its parameter
    tree as it is (checkpoints and the Hugging Face mapping hold); the numbers are checked per
    module (tests/test_encoders.py, tests/test_flow.py)."""
    config = tiny[0].copy_and_resolve_references()
    for key in ("text", "clip_vision", "dino"):
        config.model[key].depth = 3
    config.model.flow.depth = 4
    shapes = []
    for scan in (False, True):
        config.model.scan_layers = scan
        model = policy_of(config)
        assert model.clone().config.model.scan_layers == scan
        shapes.append(jax.eval_shape(lambda m=model: P.init_params(m, jax.random.key(0))))
    assert jax.tree.structure(shapes[0]) == jax.tree.structure(shapes[1])
    assert jax.tree.leaves(shapes[0]) == jax.tree.leaves(shapes[1])


def _policy_with(config, **model_keys):
    """The policy of ``config`` with ``config.model`` keys changed."""
    cfg = config.copy_and_resolve_references()
    for k, v in model_keys.items():
        cfg.model[k] = v
    return policy_of(cfg)


def _loss_program(model, params, batch) -> str:
    return str(jax.make_jaxpr(
        lambda p: P.compute_loss(model, p, batch, jax.random.key(1))[0])(params))


def _assert_same_numbers(model, other, params, batch, caches):
    """``other`` computes ``model``'s numbers on the same params: the loss, every gradient leaf
    and the sampled chunk (with the memory cache on and off, ``caches``), to float rounding."""
    loss = lambda m: jax.jit(lambda p: P.compute_loss(m, p, batch, jax.random.key(1))[0])  # noqa
    np.testing.assert_allclose(float(loss(other)(params)), float(loss(model)(params)), rtol=1e-5)
    g_ref, g = grads_of(model, params, batch), grads_of(other, params, batch)
    scale = tree_abs_max(g_ref)
    for (path, a), b in zip(jax.tree_util.tree_leaves_with_path(g), jax.tree.leaves(g_ref)):
        np.testing.assert_allclose(a, b, atol=1e-5 * scale, err_msg=jax.tree_util.keystr(path))
    obs = {k: batch[k] for k in P.OBS_KEYS if k in batch}
    for cache in caches:
        chunks = [P.sample_actions(m, params, obs, jax.random.key(2), cache_memory=cache)
                  for m in (model, other)]
        np.testing.assert_allclose(chunks[1], chunks[0], atol=1e-5)


def test_fused_qkv_gives_the_same_loss_and_gradients(tiny):
    """``model.fused_qkv``: every attention's projections from one input as one matmul (the
    ViTs' and the text's q, k, v; the flow's self-attention q, k, v and memory k, v). The
    parameter tree is the one the separate layers make, and on the same parameters the loss and
    its gradients (every leaf, the q/k/v kernels included) agree to float rounding; the
    policy's sampler gives the same chunk (the memory cache path too)."""
    config, model, params, batch = tiny
    fused = _policy_with(config, fused_qkv=True)
    shapes = jax.eval_shape(lambda: P.init_params(fused, jax.random.key(0)))
    assert jax.tree.structure(shapes) == jax.tree.structure(params)
    # the fused path really runs: its program has fewer matmuls
    assert _loss_program(fused, params, batch).count("dot_general") < \
        _loss_program(model, params, batch).count("dot_general")
    _assert_same_numbers(model, fused, params, batch, caches=(True, False))


def test_tokens_padded_once_give_the_same_loss_and_gradients(tiny):
    """``model.token_multiple``: the text, both ViTs and the flow's training memory pad their
    tokens once before their blocks (forced here to multiples of 4, where a CPU would not
    pad), masked as keys. The loss, every gradient and the sampled chunk are the unpadded
    policy's to float rounding."""
    config, model, params, batch = tiny
    padded = _policy_with(config, token_multiple=4)
    assert _loss_program(padded, params, batch).count(" pad[") > \
        _loss_program(model, params, batch).count(" pad[")
    _assert_same_numbers(model, padded, params, batch, caches=(True,))


def test_the_end_query_is_encoded_from_its_tokens_up_to_eos(tiny):
    """``f_e`` comes from the end-effector query's ids up to its first EOS: the causal text
    tower pooled at the EOS gives the embedding of the query padded to the whole context."""
    config, model, params, _ = tiny
    eos = config.model.text.eos_token_id
    padded = tuple(int(t) for t in model.end_query_tokens)
    short = P.end_query_prefix(padded, eos)
    assert short[-1] == eos and len(short) < len(padded) == config.model.text.context_length
    assert P.end_query_prefix((5, 6, 7), eos) == (5, 6, 7)    # no EOS: kept whole
    embed = lambda ids: model.apply(  # noqa: E731
        {"params": params}, jnp.asarray(ids, jnp.int32)[None],
        method=lambda m, t: m.text(t)["embed"][0])
    np.testing.assert_allclose(embed(short), embed(padded), rtol=1e-5, atol=1e-6)


def test_one_text_pass_serves_the_instruction_and_the_end_query(tiny):
    """``encode(joint_text=True)`` (what ``sample_actions`` asks for): the instruction and the
    end-effector query's padded ids as one text pass of B + 1 rows, with the two-pass
    encoding's f_x, f_e and anchor maps to rounding, and one text pass fewer in the program."""
    config, model, params, batch = tiny
    assert config.loss.use_end_branch
    enc = lambda joint: (lambda m, i, t: m.encode(i, t, joint_text=joint))  # noqa: E731
    args = ({"params": params}, batch["images"][:2], batch["tokens"][:2])
    two, one = (model.apply(*args, method=enc(j)) for j in (False, True))
    for key in ("f_x", "f_e", "anchor_logits", "refined"):
        np.testing.assert_allclose(one[key], two[key], rtol=1e-5, atol=1e-5, err_msg=key)
    dots = lambda joint: str(jax.make_jaxpr(  # noqa: E731
        lambda p, i, t: model.apply({"params": p}, i, t, method=enc(joint)))(
            params, *args[1:])).count("dot_general")
    depth = config.model.text.depth
    assert dots(False) - dots(True) >= 4 * depth, "the end query still has its own text pass"


def test_validation_compiles_once_for_every_batch(tiny):
    """``train.make_val_loss``: batch i's fixed key is traced, so the batches of a validation
    share one program (a static index compiled once per batch); the key still follows i."""
    from posa_jax.train import make_val_loss
    _, model, params, batch = tiny
    val = make_val_loss(model)
    losses = [float(val(params, batch, i)[0]) for i in (0, 1, 2, 0)]
    assert val._cache_size() == 1, "the validation recompiled for another batch index"
    assert losses[0] == losses[3] and len(set(losses[:3])) == 3
    static = jax.jit(lambda p, b, i: P.compute_loss(model, p, b, jax.random.PRNGKey(i))[0],
                     static_argnums=2)
    assert np.isclose(float(static(params, batch, 1)), losses[1], rtol=1e-5)
