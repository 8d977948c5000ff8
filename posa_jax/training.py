"""The optimizer and the one jit-compiled train step.

- AdamW (paper: lr 3e-4, betas (0.95, 0.999), eps 1e-8, weight decay 1e-6) behind global-norm
  gradient clipping, with linear warm-up then cosine decay.
- One flat optimizer state (``config.optim.flat``, off by default): the clip and AdamW work on all
  trainable parameters raveled into one vector (``optax.flatten``), so the step carries a few
  large element-wise ops instead of a dozen per parameter leaf (several hundred leaves: most of
  the step's program, its compile time and its small kernels). Same update, to rounding; the
  checkpoint's ``opt_state`` then holds vectors, not trees.
- Per-module freezing: ``config.optim.freeze = "dino,clip_vision"`` routes those top-level
  parameter subtrees to ``optax.set_to_zero`` (no update, no optimizer moments).
- The anchor-only warm-up stage (paper: 20k of 200k steps) is a weight on the action loss
  computed from the step counter inside the step, so both stages share one compiled function.
- Mixed precision: parameters and optimizer state are float32; ``config.train.compute_dtype``
  sets the modules' compute dtype (bf16 matmuls, float32 losses).
- EMA weights (``config.train.ema_decay`` > 0) are kept in the state, and they are what is
  validated, kept as best and exported.
- The step's randomness is ``fold_in(state.rng, state.step)``: a resumed run draws exactly the
  numbers an uninterrupted one would.
- ``make_multi_step``: k steps in one compiled ``lax.scan`` (``config.train.steps_per_dispatch``).
"""

from __future__ import annotations

from typing import Any, Callable

import flax
import jax
import jax.flatten_util
import jax.numpy as jnp
import optax

from posa_jax.augment import augment_batch
from posa_jax.models.policy import PosAPolicy, compute_loss


@flax.struct.dataclass
class TrainState:
    step: jnp.ndarray        # int32 []
    params: Any
    opt_state: Any
    rng: jax.Array           # base key; the step's key is fold_in(rng, step)
    ema: Any = None          # EMA of params (config.train.ema_decay > 0), else None

    @property
    def eval_params(self):
        """The weights to evaluate and export: the EMA when kept, else the params."""
        return self.params if self.ema is None else self.ema


def learning_rate(optim) -> optax.Schedule:
    """Linear warm-up from 0 to ``lr`` over ``warmup_steps``, cosine to ``lr * min_lr_ratio`` at
    ``total_steps``."""
    warmup = max(int(optim.warmup_steps), 0)
    total = max(int(optim.total_steps), warmup + 1)
    return optax.warmup_cosine_decay_schedule(0.0, optim.lr, warmup, total,
                                              optim.lr * optim.min_lr_ratio)


def frozen_modules(optim, params) -> tuple[str, ...]:
    names = tuple(n.strip() for n in optim.freeze.split(",") if n.strip())
    unknown = [n for n in names if n not in params]
    if unknown:
        raise ValueError(f"config.optim.freeze names {unknown}, which are not modules of this "
                         f"policy; valid: {sorted(params)}")
    return names


def make_optimizer(optim, params) -> optax.GradientTransformation:
    frozen = frozen_modules(optim, params)
    adamw = optax.chain(
        optax.clip_by_global_norm(optim.clip_norm),
        optax.adamw(learning_rate(optim), b1=optim.b1, b2=optim.b2, eps=optim.eps,
                    weight_decay=optim.weight_decay))
    if optim.flat:
        adamw = optax.flatten(adamw)
    if not frozen:
        return adamw
    labels = {k: jax.tree.map(lambda _: "frozen" if k in frozen else "train", v)
              for k, v in params.items()}
    return optax.multi_transform({"train": adamw, "frozen": optax.set_to_zero()}, labels)


def init_train_state(params, tx: optax.GradientTransformation, rng: jax.Array,
                     ema: bool = False) -> TrainState:
    return TrainState(step=jnp.zeros((), jnp.int32), params=params, opt_state=tx.init(params),
                      rng=rng, ema=jax.tree.map(jnp.copy, params) if ema else None)


def ema_update(ema, params, decay: float, step):
    """One EMA step with the usual warm-up: rate min(decay, (1 + step) / (10 + step))."""
    d = jnp.minimum(decay, (1.0 + step) / (10.0 + step)).astype(jnp.float32)
    flat_e, unravel = jax.flatten_util.ravel_pytree(ema)  # one element-wise op, not one a leaf
    flat_p, _ = jax.flatten_util.ravel_pytree(params)
    return unravel(d * flat_e + (1.0 - d) * flat_p)


def grad_norm(grads, flat: bool = True) -> jax.Array:
    """The global L2 norm, computed as the optimizer's clip computes its own (optax's squared
    norm, over the raveled leaves with ``flat``, per leaf otherwise), so that the compiler
    merges the two (HLO CSE) instead of reducing, and raveling, the gradients twice."""
    tree = jax.flatten_util.ravel_pytree(grads)[0] if flat else grads
    return jnp.sqrt(optax.tree.norm(tree, squared=True))


def make_train_step(model: PosAPolicy, config, tx: optax.GradientTransformation
                    ) -> Callable[[TrainState, dict], tuple[TrainState, dict]]:
    """Returns ``step(state, batch) -> (state, metrics)``, not yet jitted (callers choose the
    shardings); metrics are float32 scalars."""
    schedule = learning_rate(config.optim)
    warmup = int(config.optim.anchor_warmup_steps)
    shift = int(config.train.shift_pixels)

    def step(state: TrainState, batch: dict):
        rng = jax.random.fold_in(state.rng, state.step)
        if shift:
            rng, rng_aug = jax.random.split(rng)
            batch = augment_batch(batch, rng_aug, shift)
        action_weight = jnp.where(state.step < warmup, 0.0, 1.0)
        grad_fn = jax.value_and_grad(
            lambda p: compute_loss(model, p, batch, rng, action_weight, train=True), has_aux=True)
        (loss, metrics), grads = grad_fn(state.params)
        updates, opt_state = tx.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        metrics = dict(metrics, grad_norm=grad_norm(grads, bool(config.optim.flat)),
                       lr=schedule(state.step),
                       anchor_stage=1.0 - action_weight)
        metrics = {k: jnp.asarray(v, jnp.float32) for k, v in metrics.items()}
        ema = None if state.ema is None else ema_update(
            state.ema, params, float(config.train.ema_decay), state.step)
        new = state.replace(step=state.step + 1, params=params, opt_state=opt_state, ema=ema)
        return new, metrics

    return step


def make_multi_step(step: Callable[[TrainState, dict], tuple[TrainState, dict]]
                    ) -> Callable[[TrainState, dict], tuple[TrainState, dict]]:
    """``step`` (``make_train_step``'s) over a stacked batch [k, B, ...]: k steps in one
    ``lax.scan``, one dispatch; returns (state, metrics [k])."""
    def multi(state: TrainState, batches: dict):
        return jax.lax.scan(step, state, batches)

    return multi
