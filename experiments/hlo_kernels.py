"""The kernels of a compiled program, read off its HLO text (``compiled.as_text()``; e.g. the
``<call>.hlo.txt`` files ``bench_policy --hlo_dir`` keeps from a GPU), with no device: for the
entry computation and for each while loop's body that the entry runs (once per iteration, e.g.
the flow's Euler steps), the kernel-launching instructions (fusions, library calls, unfused
dots and convolutions; a fusion's insides are one kernel of its caller) counted by kind
(``loop_add_fusion``, ``custom-call __cublas$gemm``) and by model scope (``posa_jax.profiling
.scope`` of their ``op_name``).

    python -m experiments.hlo_kernels FILE [--depth 3] [--top 20] [--out JSON]
"""

from __future__ import annotations

import argparse
import collections
import json
import re

LAUNCHING = re.compile(r"=.*\b(fusion|custom-call|dot|convolution)\(")
WHILE_BODY = re.compile(r"\bwhile\(.*\bbody=%?([\w.\-]+)")
OP_NAME = re.compile(r'op_name="([^"]+)"')
TARGET = re.compile(r'custom_call_target="([^"]+)"')
CALLED = re.compile(r"=.*(?<![-\w])call\(.*\bto_apply=%?([\w.\-]+)")


def computations(text: str) -> tuple[str | None, dict[str, list[str]]]:
    """(the entry's name, every computation's instruction lines by name)."""
    comps, name, entry = {}, None, None
    for line in text.splitlines():
        if line and not line[0].isspace() and line.rstrip().endswith("{"):
            name = line.split("(")[0].replace("ENTRY", "").strip().lstrip("%")
            comps[name] = []
            if line.startswith("ENTRY"):
                entry = name
        elif name:
            comps[name].append(line)
    return entry, comps


def _inlined(comps: dict[str, list[str]], name: str) -> list[str]:
    """A computation's lines with those of the computations it ``call``s (run once per run
    of it; the CPU backend wraps a while loop in one) in their place."""
    out = []
    for line in comps.get(name, []):
        m = CALLED.search(line)
        out.extend(_inlined(comps, m.group(1)) if m else [line])
    return out


def launched(text: str) -> dict[str, list[str]]:
    """``entry`` and ``loop:<body>`` (each while body the entry runs) -> their
    kernel-launching instruction lines."""
    entry, comps = computations(text)
    if entry is None:
        return {}
    lines = _inlined(comps, entry)
    bodies = [m.group(1) for m in map(WHILE_BODY.search, lines) if m]
    out = {"entry": lines}
    out.update({f"loop:{b}": _inlined(comps, b) for b in bodies})
    return {k: [ln for ln in v if LAUNCHING.search(ln)] for k, v in out.items()}


def kernel_counts(text: str) -> dict[str, int]:
    """``entry`` / ``loop:<body>`` -> the number of kernels each launches (once per run of
    it)."""
    return {k: len(v) for k, v in launched(text).items()}


def kind(line: str) -> str:
    """An instruction line -> its kind: the fusion's name without its number, or the
    custom call's target."""
    target = TARGET.search(line)
    if target:
        return f"custom-call {target.group(1)}"
    name = line.split("=")[0].strip().lstrip("%")
    return re.sub(r"[._]\d+$", "", name)


def breakdown(text: str, depth: int = 3, top: int = 20) -> dict:
    """Per computation: its kernel count, and the ``top`` kinds and scopes by count."""
    from posa_jax.profiling import scope
    out = {}
    for comp, lines in launched(text).items():
        kinds = collections.Counter(kind(ln) for ln in lines)
        scopes = collections.Counter(
            scope(m.group(1), depth, True) if m else "none"
            for m in map(OP_NAME.search, lines))
        out[comp] = dict(kernels=len(lines), by_kind=dict(kinds.most_common(top)),
                         by_scope=dict(scopes.most_common(top)))
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("file")
    ap.add_argument("--depth", type=int, default=3, help="module levels of a scope")
    ap.add_argument("--top", type=int, default=20)
    ap.add_argument("--out", default="")
    args = ap.parse_args()
    with open(args.file) as f:
        res = breakdown(f.read(), args.depth, args.top)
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
