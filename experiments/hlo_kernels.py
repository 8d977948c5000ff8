"""The kernels of a compiled program, read off its HLO text with no device
(``posa_jax.profiling.kernel_breakdown``): e.g. the ``<call>.hlo.txt`` files that
``bench_policy --hlo_dir`` keeps from a GPU. For the entry computation and for each while
loop's body the entry runs (once per iteration, e.g. the flow's Euler steps), it prints the
kernel-launching instructions counted by kind (``loop_add_fusion``, ``custom-call
__cublas$gemm``) and by model scope, and writes them as JSON with ``--out``.

    python -m experiments.hlo_kernels FILE [--depth 3] [--top 20] [--out JSON]
"""

from __future__ import annotations

import argparse
import json

from posa_jax.profiling import kernel_breakdown


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("file")
    ap.add_argument("--depth", type=int, default=3, help="module levels of a scope")
    ap.add_argument("--top", type=int, default=20)
    ap.add_argument("--out", default="")
    args = ap.parse_args()
    with open(args.file) as f:
        res = kernel_breakdown(f.read(), args.depth, args.top)
    if not res:
        raise SystemExit(f"{args.file}: no ENTRY computation; pass a compiled program's HLO "
                         "text (compiled.as_text())")
    for comp, r in res.items():
        print(f"{comp}: {r['kernels']} kernels")
        for what in ("by_kind", "by_scope"):
            print("  " + what + ": " + ", ".join(f"{k} {v}" for k, v in r[what].items()))
    if args.out:
        with open(args.out, "w") as f:
            json.dump(dict(file=args.file, computations=res), f, indent=1)


if __name__ == "__main__":
    main()
