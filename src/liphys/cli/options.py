"""Command-line options declared once: by the config dataclass field they fill.

``add_fields`` gives a parser one ``--flag`` per named field of a dataclass (``batch_size``
-> ``--batch-size``), its type from the field's annotation (a bool becomes ``--x/--no-x``,
a tuple ``nargs``), its help from the field's docstring (the string literal under it in
the class body, read from the source) and, where a preset fills the field, its value in
each preset, read when the parser is built: a changed default shows in ``--help`` with
no edit here. Every such flag defaults to None, "the preset's", so the command line
overrides a preset only where a flag is given."""

from __future__ import annotations

import argparse
import ast
import dataclasses
import functools
import inspect
import re
import textwrap
from pathlib import Path


@functools.cache
def field_docs(cls) -> dict[str, str]:
    """Field name -> the docstring under it in ``cls``'s body (plain text, one line)."""
    tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    body = tree.body[0].body
    out = {}
    for node, nxt in zip(body, body[1:], strict=False):
        if (
            isinstance(node, ast.AnnAssign)
            and isinstance(node.target, ast.Name)
            and isinstance(nxt, ast.Expr)
            and isinstance(nxt.value, ast.Constant)
            and isinstance(nxt.value.value, str)
        ):
            text = re.sub(r"``([^`]*)``", r"\1", nxt.value.value)
            out[node.target.id] = " ".join(text.split())
    return out


def _kind(annotation: str):
    """(type, nargs, is_bool) of a field annotation written as a string."""
    a = annotation.replace(" ", "")
    if a == "bool":
        return None, None, True
    m = re.fullmatch(r"tuple\[(int|float|str)(?:,\1)*\]", a)
    if m:
        n = a.count(",") + 1
        return {"int": int, "float": float, "str": str}[m.group(1)], n, False
    if a.startswith("tuple[") and a.endswith(",...]"):
        return {"int": int, "float": float, "str": str}[a[6:-5]], "+", False
    for name, t in (("int", int), ("float", float), ("str", str)):
        if a in (name, f"{name}|None"):
            return t, None, False
    raise TypeError(f"no command-line form for a field annotated {annotation!r}")


def _value(v) -> str:
    if isinstance(v, tuple):
        return " ".join(map(_value, v)) if v else "none"
    if isinstance(v, bool):
        return "on" if v else "off"
    if v == "":
        return "none"
    return f"{v:g}" if isinstance(v, float) else str(v)


def add_fields(
    parser: argparse.ArgumentParser,
    cls,
    names: list[str],
    presets: dict | None = None,
    default=None,
    choices: dict[str, tuple] | None = None,
    metavars: dict[str, object] | None = None,
    helps: dict[str, str] | None = None,
    prefix: str = "",
    flags: dict[str, str] | None = None,
) -> None:
    """One flag per field of ``names`` (see the module docstring); with ``prefix`` it is
    ``--PREFIX-field`` (parsed into ``PREFIX_field``), for two configs that share a field
    name; ``flags``: field -> another flag name (``n_train`` -> ``train``: ``--train``,
    parsed into ``train``). ``presets``: name ->
    instance, whose values the help lists; ``default``: an instance whose value the help
    gives instead, where no preset fills the field; ``helps``: a text to use in place of
    a field's docstring; ``choices``, ``metavars``: argparse's, by field."""
    docs = field_docs(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    for name in names:
        f = fields[name]
        typ, nargs, is_bool = _kind(f.type if isinstance(f.type, str) else f.type.__name__)
        text = (helps or {}).get(name) or docs.get(name, "")
        if presets:
            vals = ", ".join(f"{p} {_value(getattr(inst, name))}" for p, inst in presets.items())
            text += f" (default: the preset's; {vals})"
        elif default is not None:
            text += f" (default {_value(getattr(default, name))})"
        kw: dict = {"default": None, "help": text.replace("%", "%%")}
        if is_bool:
            kw["action"] = argparse.BooleanOptionalAction
        else:
            kw["type"] = typ
            if nargs is not None:
                kw["nargs"] = nargs
        if choices and name in choices:
            kw["choices"] = choices[name]
        if metavars and name in metavars:
            kw["metavar"] = metavars[name]
        parser.add_argument("--" + _dest(name, prefix, flags).replace("_", "-"), **kw)


def _module_file(module: str) -> Path:
    """The source file of ``module`` without importing it or its parent packages (which
    ``importlib.util.find_spec`` would: ``liphys.eval``'s ``__init__`` loads torch)."""
    import importlib.util

    top, *rest = module.split(".")
    origin = Path(importlib.util.find_spec(top).origin)
    if not rest:
        return origin
    path = origin.parent.joinpath(*rest)
    return path / "__init__.py" if path.is_dir() else path.with_suffix(".py")


@functools.cache
def signature_defaults(module: str, func: str) -> dict[str, tuple[str, object]]:
    """Keyword -> (annotation as written, default) of ``module.func``, read from its source
    without importing it (a library function's defaults, for ``add_params``; importing
    would load torch to build a parser). Only literal defaults are kept."""
    tree = ast.parse(_module_file(module).read_text())
    node = next(
        (n for n in tree.body if isinstance(n, ast.FunctionDef | ast.AsyncFunctionDef)
         and n.name == func), None,
    )  # fmt: skip
    if node is None:  # a maintainer's slip: name the module that defines it
        raise LookupError(f"{module} defines no function {func!r} (a re-export is not read)")
    a = node.args
    pos = a.posonlyargs + a.args
    pairs = list(zip(pos[len(pos) - len(a.defaults) :], a.defaults, strict=True))
    pairs += [(k, d) for k, d in zip(a.kwonlyargs, a.kw_defaults, strict=True) if d is not None]
    out = {}
    for arg, d in pairs:
        try:
            value = ast.literal_eval(d)
        except ValueError:
            continue
        out[arg.arg] = (ast.unparse(arg.annotation) if arg.annotation else "", value)
    return out


def add_params(
    parser: argparse.ArgumentParser,
    func: str,
    helps: dict[str, str],
    flags: dict[str, str] | None = None,
    metavars: dict[str, object] | None = None,
) -> None:
    """One flag per keyword of the library function ``func`` (``module:function``) named
    in ``helps``, whose default and type come from the function's signature: a changed
    default there shows in ``--help`` and is what the command runs. A bool defaulting to
    True becomes ``--no-NAME``, one defaulting to False ``--NAME``; ``flags``: keyword ->
    another flag name (parsed under the keyword); a default of None is left to the help
    text to explain. ``params`` reads them back."""
    module, _, name = func.partition(":")
    sig = signature_defaults(module, name)
    for key, text in helps.items():
        annotation, value = sig[key]
        flag = (flags or {}).get(key, key).replace("_", "-")
        text = text.replace("%", "%%")
        if isinstance(value, bool):
            action = "store_false" if value else "store_true"
            parser.add_argument(
                f"--no-{flag}" if value else f"--{flag}", dest=key, action=action, help=text
            )
            continue
        typ, nargs, _ = _kind(annotation) if annotation else (type(value), None, False)
        # A default of None means something only the help can say ("default: all").
        shown = "" if value is None else f" (default {_value(value)})"
        kw: dict = {"dest": key, "type": typ, "default": value, "help": text + shown,
                    "metavar": flag.upper().replace("-", "_")}  # fmt: skip
        if nargs is not None:
            kw["nargs"] = nargs
        if metavars and key in metavars:
            kw["metavar"] = metavars[key]
        parser.add_argument(f"--{flag}", **kw)


def params(args, helps: dict[str, str]) -> dict:
    """The parsed values of ``add_params``' flags, by keyword."""
    return {k: getattr(args, k) for k in helps}


def _dest(name: str, prefix: str = "", flags: dict[str, str] | None = None) -> str:
    flag = (flags or {}).get(name, name)
    return f"{prefix}_{flag}" if prefix else flag


def field_values(args, names: list[str], prefix: str = "", flags=None) -> dict:
    """The parsed values of ``add_fields``' flags, by field name (None: not given)."""
    return {n: getattr(args, _dest(n, prefix, flags)) for n in names}


def given(values: dict) -> dict:
    """The entries of ``field_values`` given on the command line."""
    return {k: v for k, v in values.items() if v is not None}


def visual_preset(args):
    """The visual preset of ``--preset``, with the flags that override its sizes."""
    from liphys.presets import get_visual_preset

    return get_visual_preset(
        args.preset,
        n_frames=getattr(args, "frames", None),
        n_views=getattr(args, "views", None),
        width=getattr(args, "size", None),
        height=getattr(args, "size", None),
        spp=getattr(args, "spp", None),
    )


def sampling_arg(p, default: str | None) -> None:
    """``--sampling``, of ``estimate-initial`` and of ``learn`` (None: not given, which
    ``learn`` reads as ``DEFAULT_SAMPLING`` where it estimates a first frame)."""
    from liphys.stages.configs import DEFAULT_SAMPLING, SAMPLINGS

    p.add_argument(
        "--sampling", choices=SAMPLINGS, default=default,
        help="how the estimated first frame's particles fill its occupancy: lattice (a 2 r "
        "lattice clipped to it), random (uniform, the paper's) or relaxed (random, then "
        f"spread to an even 2 r spacing); default: {DEFAULT_SAMPLING}",
    )  # fmt: skip


def initial_out(video) -> Path:
    """``estimate-initial``'s default output folder: ``VIDEO.initial`` beside the video."""
    return Path(video).with_name(Path(video).name + ".initial")


def field_pairs(cls, pairs: list[str] | None, flag: str) -> dict:
    """``NAME=VALUE`` strings as fields of the dataclass ``cls``, each value read by its
    field's type (a bool from true/false, 1/0, yes/no); a name or value that does not
    fit is refused, naming ``flag``."""
    from liphys.errors import ConfigError

    known = {f.name: f for f in dataclasses.fields(cls)}
    out = {}
    for pair in pairs or ():
        name, sep, text = pair.partition("=")
        if not sep or name not in known:
            raise ConfigError(
                f"{flag} {pair!r}: give NAME=VALUE with NAME one of {', '.join(sorted(known))}"
            )
        t, nargs, is_bool = _kind(str(known[name].type))
        try:
            if is_bool:
                if text.lower() not in ("true", "false", "1", "0", "yes", "no"):
                    raise ValueError(text)
                out[name] = text.lower() in ("true", "1", "yes")
            elif nargs is not None:
                out[name] = tuple(t(x) for x in text.split(","))
            else:
                out[name] = t(text)
        except ValueError:
            raise ConfigError(f"{flag} {pair!r}: {text!r} is not a {known[name].type}") from None
    return out
