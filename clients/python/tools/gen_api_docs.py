"""Writes ``docs/API.md``, the API reference, from the package's docstrings and signatures
(``inspect``), so the reference says what the code does; ``tests/test_docs.py`` fails when
the committed file is out of date. Run after changing a public docstring or signature::

    python clients/python/tools/gen_api_docs.py
"""

from __future__ import annotations

import argparse
import dataclasses
import enum
import inspect
import re
import sys
from pathlib import Path
from typing import Any, List

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
TARGET = ROOT / "docs" / "API.md"
sys.path.insert(0, str(ROOT))

import flyscan_client  # noqa: E402
from flyscan_client import errors, models  # noqa: E402


def _doc(obj: Any) -> str:
    """The docstring with its reST markup made Markdown (roles and double backquotes)."""
    text = inspect.getdoc(obj) or ""
    text = re.sub(r":(?:class|meth|func|mod|attr|data):`~?([^`]+)`", r"`\1`", text)
    text = re.sub(r"``([^`]+)``", r"`\1`", text)
    return _attributes(text)


def _attributes(text: str) -> str:
    """A Google-style ``Attributes:`` section as a Markdown list (indented, it would render
    as a code block)."""
    out: List[str] = []
    in_section = False
    for line in text.splitlines():
        if line.strip() == "Attributes:":
            in_section = True
            out.append("Attributes:")
            out.append("")
            continue
        if in_section and line.startswith("        ") and out:
            out[-1] += " " + line.strip()
        elif in_section and line.startswith("    "):
            name, _, rest = line.strip().partition(": ")
            out.append(f"- `{name}`: {rest}")
        else:
            in_section = False
            out.append(line)
    return "\n".join(out)


def _annotation(value: Any) -> str:
    if isinstance(value, str):
        return value.replace("'", "").replace('"', "")
    return inspect.formatannotation(value)


def _default(value: Any) -> str:
    if isinstance(value, enum.Enum):
        return f"{type(value).__name__}.{value.name}"
    if isinstance(value, int) and not isinstance(value, bool) and value >= 1 << 20:
        return f"{value >> 20} << 20" if value % (1 << 20) == 0 else repr(value)
    return repr(value)


def _signature(func: Any, *, drop_self: bool = True) -> str:
    """``(a: int, *, b: str = 'x') -> T`` with annotations unquoted (the package uses
    postponed annotations, which inspect shows as quoted strings)."""
    sig = inspect.signature(func)
    params = list(sig.parameters.values())
    if drop_self and params and params[0].name in ("self", "cls"):
        params = params[1:]
    parts: List[str] = []
    keyword_only_marked = False
    for p in params:
        if p.kind == p.KEYWORD_ONLY and not keyword_only_marked:
            parts.append("*")
            keyword_only_marked = True
        prefix = {p.VAR_POSITIONAL: "*", p.VAR_KEYWORD: "**"}.get(p.kind, "")
        if p.kind == p.VAR_POSITIONAL:
            keyword_only_marked = True
        text = prefix + p.name
        if p.annotation is not p.empty:
            text += f": {_annotation(p.annotation)}"
        if p.default is not p.empty:
            text += f" = {_default(p.default)}" if p.annotation is not p.empty else f"={_default(p.default)}"
        parts.append(text)
    out = f"({', '.join(parts)})"
    if sig.return_annotation is not sig.empty and _annotation(sig.return_annotation) != "None":
        out += f" -> {_annotation(sig.return_annotation)}"
    return out


def _members(cls: type) -> List[tuple]:
    out = []
    for name, member in vars(cls).items():
        if name.startswith("_"):
            continue
        if isinstance(member, property):
            out.append((name, "property", member))
        elif isinstance(member, (staticmethod, classmethod)):
            out.append((name, "method", getattr(cls, name)))
        elif callable(member):
            out.append((name, "method", member))
    return out


def _class(cls: type, level: str = "##") -> List[str]:
    lines = [f"{level} `{cls.__name__}`", ""]
    if dataclasses.is_dataclass(cls):
        lines += ["```python", f"{cls.__name__}{_signature(cls, drop_self=False)}", "```", ""]
    elif not issubclass(cls, (enum.Enum, BaseException)):
        init = cls.__init__  # type: ignore[misc]
        lines += ["```python", f"{cls.__name__}{_signature(init)}", "```", ""]
    lines += [_doc(cls), ""]
    if issubclass(cls, enum.Enum):
        lines += ["Values: " + ", ".join(f"`{m.value}`" for m in cls), ""]
        return lines
    for name, what, member in _members(cls):
        if what == "property":
            lines += [f"- `{name}` (property): {_doc(member).splitlines()[0] if _doc(member) else ''}"]
            continue
        asynchronous = inspect.iscoroutinefunction(member) or inspect.isasyncgenfunction(member)
        prefix = "async " if asynchronous else ""
        if lines[-1] != "":
            lines.append("")
        lines += [f"### `{prefix}{cls.__name__}.{name}{_signature(member)}`", ""]
        if _doc(member):
            lines += [_doc(member), ""]
    if lines[-1] != "":
        lines.append("")
    return lines


def generate() -> str:
    out: List[str] = [
        "# flyscan-client API reference",
        "",
        "Generated from the docstrings by `tools/gen_api_docs.py`; do not edit by hand.",
        "",
        "## Package",
        "",
        _doc(flyscan_client),
        "",
    ]
    sync = flyscan_client.Client
    out += ["## `Client`", "", "```python", f"Client{_signature(sync.__init__)}", "```", ""]
    out += [_doc(sync), "", "Methods (each documented under `AsyncClient` below):", ""]
    for name, what, member in _members(sync):
        if what == "method":
            out.append(f"- `Client.{name}{_signature(member)}`")
    out.append("")
    out += _class(flyscan_client.AsyncClient)
    for cls in (
        flyscan_client.CaptureResult,
        flyscan_client.Outcome,
        flyscan_client.BulkProgress,
        flyscan_client.ResumeState,
        flyscan_client.LocalServer,
    ):
        out += _class(cls)
    out += ["## Functions", ""]
    for func in (
        flyscan_client.job_idempotency_key,
        flyscan_client.default_state_dir,
        flyscan_client.find_binary,
        flyscan_client.from_json,
        flyscan_client.to_json,
    ):
        out += [f"### `{func.__name__}{_signature(func, drop_self=False)}`", "", _doc(func), ""]
    out += ["## Errors", "", _doc(errors), ""]
    for name in errors.__all__:
        out += _class(getattr(errors, name), "###")
    out += ["## Models", "", _doc(models), ""]
    for name in models.__all__:
        value = getattr(models, name)
        if isinstance(value, type):
            out += _class(value, "###")
    text = "\n".join(out)
    while "\n\n\n" in text:
        text = text.replace("\n\n\n", "\n\n")
    return text.rstrip() + "\n"


def main(argv: Any = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("-o", "--output", default=str(TARGET))
    args = parser.parse_args(argv)
    Path(args.output).parent.mkdir(parents=True, exist_ok=True)
    Path(args.output).write_text(generate())
    print(f"wrote {args.output}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
