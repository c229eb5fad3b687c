"""The ``key=value`` command lines of ``trainers.evaluate`` and ``trainers.plot``, with a ``--help`` that lists
every key.

Training and the planner parse hydra overrides (config groups, sweeps); these two tools only read and draw run
directories, whose names contain hydra's grammar (``mp=vmp,phase=relu,seed=0``), so they take the same
``key=value`` words through OmegaConf's dotlist parser, where only the first ``=`` of a word separates. Keys are
the fields of a dataclass; each field's ``help`` metadata is its line in ``--help``.
"""

from __future__ import annotations

import dataclasses
import sys
from typing import Any

from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import ConfigKeyError, ValidationError

__all__ = ["arg", "parse"]


def arg(default: Any = None, help: str = "", **kwargs) -> Any:
    """A dataclass field with its ``--help`` line."""
    if isinstance(default, list):
        return dataclasses.field(default_factory=lambda: list(default), metadata={"help": help}, **kwargs)
    return dataclasses.field(default=default, metadata={"help": help}, **kwargs)


def _usage(schema: type, prog: str, summary: str) -> str:
    lines = [f"usage: {prog} key=value ...", "", summary, "", "keys:"]
    fields = dataclasses.fields(schema)
    width = max(len(f.name) for f in fields)
    for f in fields:
        default = f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default
        shown = "required" if default is dataclasses.MISSING or default == "???" else f"default {default!r}"
        lines.append(f"  {f.name.ljust(width)}  {f.metadata.get('help', '')} ({shown})")
    return "\n".join(lines)


def parse(schema: type, argv: list[str] | None, *, prog: str, summary: str) -> DictConfig:
    """``argv`` (default ``sys.argv[1:]``) as ``key=value`` words checked against ``schema``'s fields.

    Raises
    ------
    SystemExit
        With the usage for ``--help``/``-h`` (exit code 0), a word without ``=``, an unknown key or a value of
        the wrong type (naming the key).
    """
    argv = sys.argv[1:] if argv is None else list(argv)
    usage = _usage(schema, prog, summary)
    if any(word in ("-h", "--help") for word in argv):
        print(usage)
        raise SystemExit(0)
    for word in argv:
        if "=" not in word or word.startswith("="):
            raise SystemExit(f"{prog}: expected key=value, got {word!r}\n\n{usage}")
    try:
        return OmegaConf.merge(OmegaConf.structured(schema), OmegaConf.from_dotlist(argv))
    except (ConfigKeyError, ValidationError) as err:
        raise SystemExit(f"{prog}: {err.msg}\n\n{usage}") from None
