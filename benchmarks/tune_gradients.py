"""Accuracy of the tuning gradient path: relaxation bias, QP derivative, iteration budget.

    .venv/bin/python benchmarks/tune_gradients.py            # about 15 minutes on 2 cores

On ``--scenarios`` training scenarios of sweeps/tune_default.toml's family (its rollout
duration), prints:

1. the smoothed objective against the exact one (mean over scenarios) as the temperatures are
   scaled by 1, 0.1, 0.01, 0.001;
2. the gradient (one-step QP derivative) in float64 with the QP stopped at mu <= 1e-10 (60
   iterations) against central differences (h = 1e-4 in the unconstrained coordinates), per
   tuned field;
3. the production gradient (float32, the QP's own stopping rule) and its error against 2;
4. the unrolled QP derivative (float32) against 2;
5. a reduced QP budget on the gradient path (grad_qp_iters): the loss and gradient against
   the full budget.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

os.environ.setdefault("XLA_FLAGS", f"--xla_force_host_platform_device_count={os.cpu_count()}")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from jax_acc.core import velocity_qp
from jax_acc.core.params import ACCParams
from jax_acc.studies import tuning


def _cast(tree, dtype):
  return jax.tree_util.tree_map(
    lambda x: (
      jnp.asarray(x).astype(dtype) if jnp.issubdtype(jnp.asarray(x).dtype, jnp.floating) else x
    ),
    tree,
  )


def _vec(g, fields):
  return np.array([float(g[k]) for k in fields])


def _rel(a, ref):
  return np.abs(a - ref) / np.maximum(np.abs(ref), 1e-12)


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--config", default="sweeps/tune_default.toml")
  parser.add_argument("--scenarios", type=int, default=32)
  parser.add_argument("--budgets", type=int, nargs="*", default=[20, 15, 10])
  args = parser.parse_args(argv)
  config, family, _ = tuning.load_config(args.config)
  obj, relax, fields = config.objective, config.relax, config.fields
  para = tuning.Parametrisation.make(fields, dict(config.bounds))
  dur = family.duration
  batch32 = tuning.scenarios(family, config.train_seed, args.scenarios)
  p32 = _cast(ACCParams(), jnp.float32)
  u32 = para.to_unconstrained(ACCParams())
  t0 = time.perf_counter()

  print(f"# {args.scenarios} scenarios of {family.name} (seed {config.train_seed}), {dur:g} s")
  exact = jax.jit(lambda p: tuning.evaluate(p, batch32, dur, obj))(p32)
  smooth = jax.jit(lambda r: tuning.smoothed_loss(p32, batch32, dur, obj, r)[1])
  print("\n1. smoothed vs exact objective (float32)")
  print("| temperature factor | smoothed | exact | |difference| | per-scenario 90th pct |")
  print("|---|---|---|---|---|")
  for factor in (1.0, 0.1, 0.01, 0.001):
    terms = smooth(relax.scaled(factor))
    per = np.abs(np.asarray(terms["total"] - exact["total"]))
    print(
      f"| {factor:g} | {float(jnp.mean(terms['total'])):.5f} | "
      f"{float(jnp.mean(exact['total'])):.5f} | "
      f"{abs(float(jnp.mean(terms['total'] - exact['total']))):.2e} | "
      f"{np.quantile(per, 0.9):.2e} |"
    )

  with jax.enable_x64(True):
    # The reference: the QP stopped at mu <= 1e-10 (smooth at h; running on to mu -> 0 makes
    # the KKT system too ill-conditioned for its derivative, tests/studies/test_tuning.py).
    reference = {"_MU_STOP": 1e-10, "_MU_REL": 0.0, "_RESIDUAL_STOP": 1e-9}
    saved = {k: getattr(velocity_qp, k) for k in reference}
    for k, v in reference.items():
      setattr(velocity_qp, k, v)
    try:
      batch64 = _cast(batch32, jnp.float64)
      base64 = _cast(ACCParams(qp_iters=60), jnp.float64)
      relax64 = _cast(relax, jnp.float64)
      u64 = {k: jnp.float64(v) for k, v in u32.items()}
      loss64 = lambda u: tuning.smoothed_loss(
        para.to_params(u, base64), batch64, dur, obj, relax64
      )[0]
      ref = _vec(jax.jit(jax.grad(loss64))(u64), fields)
      h = 1e-4
      stack = {
        k: jnp.stack([v + h * s * (k == n) for n in fields for s in (1.0, -1.0)])
        for k, v in u64.items()
      }
      vals = np.asarray(jax.jit(jax.vmap(loss64))(stack)).reshape(len(fields), 2)
      fd = (vals[:, 0] - vals[:, 1]) / (2 * h)
    finally:
      for k, v in saved.items():
        setattr(velocity_qp, k, v)
  print("\n2-4. gradient d objective / d u per tuned field")
  grad32 = jax.jit(
    jax.grad(
      lambda u: tuning.smoothed_loss(para.to_params(u, ACCParams()), batch32, dur, obj, relax)[0]
    )
  )
  prod = _vec(grad32(u32), fields)
  unroll = _vec(
    jax.jit(
      jax.grad(
        lambda u: tuning.smoothed_loss(
          para.to_params(u, ACCParams()), batch32, dur, obj, relax, "unroll"
        )[0]
      )
    )(u32),
    fields,
  )
  print(
    "| field | float64 one-step | central difference | rel. error | float32 one-step "
    "(production) | rel. error vs float64 | float32 unrolled |"
  )
  print("|---|---|---|---|---|---|---|")
  for i, name in enumerate(fields):
    print(
      f"| {name} | {ref[i]:+.3e} | {fd[i]:+.3e} | {_rel(ref[i], fd[i]):.1%} | "
      f"{prod[i]:+.3e} | {_rel(prod[i], ref[i]):.1%} | {unroll[i]:+.3e} |"
    )
  cos = prod @ ref / np.linalg.norm(prod) / np.linalg.norm(ref)
  print(
    f"cosine(float32 one-step, float64 one-step) = {cos:.4f}; "
    f"|unrolled| / |one-step| = {np.linalg.norm(unroll) / np.linalg.norm(prod):.3g}"
  )

  print("\n5. reduced QP iteration budget on the gradient path (float32, one-step)")
  print("| grad_qp_iters | smoothed loss | rel. gradient error vs 25 (norm) | cosine |")
  print("|---|---|---|---|")
  full_loss = float(smooth(relax)["total"].mean())
  print(f"| 25 (default) | {full_loss:.5f} | 0 | 1 |")
  for iters in args.budgets:
    base = ACCParams(qp_iters=iters)
    val, g = jax.jit(
      jax.value_and_grad(
        lambda u: tuning.smoothed_loss(para.to_params(u, base), batch32, dur, obj, relax)[0]
      )
    )(u32)
    g = _vec(g, fields)
    print(
      f"| {iters} | {float(val):.5f} | {np.linalg.norm(g - prod) / np.linalg.norm(prod):.3f} "
      f"| {g @ prod / np.linalg.norm(g) / np.linalg.norm(prod):.4f} |"
    )
  print(f"\n({time.perf_counter() - t0:.0f} s)")
  return 0


if __name__ == "__main__":
  sys.exit(main())
