"""What the command-line tools share: a refusal of stray positional arguments.

absl hands a tool whatever its flags did not parse, and the tools take no positional
arguments, so ``--checkpoint a b`` used to judge ``a`` alone and drop ``b`` without a word.
"""

from __future__ import annotations


def refuse_positional(rest: list[str], hint: str = "") -> None:
    """Raises absl's ``UsageError`` (one line, exit status 1) when ``rest`` (absl's argv after
    the flags: the program, then any positional arguments) holds more than the program."""
    extra = list(rest[1:])
    if extra:
        from absl import app
        raise app.UsageError(f"unexpected argument{'s' if len(extra) > 1 else ''} "
                             f"{' '.join(map(repr, extra))}: this tool takes flags only"
                             + (f" ({hint})" if hint else ""))
