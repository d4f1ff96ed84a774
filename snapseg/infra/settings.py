"""Stage settings: one typed dataclass per stage -> command-line flags, config files and dotted overrides.

Every stage keeps its settings in a dataclass (``PretrainConfig``, ``FinetuneConfig``, ...). This module
derives from it, generically:

- **flags**: one ``--field-name`` per scalar, list or tuple field (lists and tuples comma-separated,
  booleans as ``--x/--no-x``), with the field's comment in the class source as help;
- ``--config FILE`` (YAML or JSON; a run's own written config is accepted back), ``--set KEY=VALUE``
  (dotted, repeatable: ``--set mapper.feature_dim=64``; values in YAML syntax, ``null`` for None) and
  ``--print-config`` (prints the resolved settings as YAML and exits).

Precedence: the stage's base (``--preset``, :func:`add_preset_argument`, or the class defaults) < ``--config`` < flags < ``--set``. Values are
type-checked against the dataclass hints and unknown keys are refused by their dotted names
(:class:`snapseg.infra.errors.InputError`). OmegaConf parses files and dotted overrides.
"""

from __future__ import annotations

import argparse
import dataclasses
import inspect
import io
import json
import re
import tokenize
import types
import typing
from functools import cache
from pathlib import Path
from typing import Any

from .errors import InputError

CONFIG_FLAGS = ("config", "set", "print_config")


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Shows a default only where there is one to show and the help does not state it already."""

    def _get_help_string(self, action: argparse.Action) -> str:
        help_ = action.help or ""
        if "(default" in help_ or action.default in (None, False, [], argparse.SUPPRESS) or action.required:
            return help_
        return super()._get_help_string(action)


# --- dict <-> dataclass --------------------------------------------------------------------------------
def to_dict(obj: Any) -> Any:
    """A settings dataclass as plain JSON types (tuples become lists), recursively."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, (list, tuple)):
        return [to_dict(v) for v in obj]
    if isinstance(obj, dict):
        return {k: to_dict(v) for k, v in obj.items()}
    if isinstance(obj, Path):
        return str(obj)
    return obj


def from_dict(cls: type, d: Any, where: object, prefix: str = "") -> Any:
    """Build ``cls`` from a plain dict: unknown keys refused (dotted names), values checked against the
    type hints, nested dataclasses built recursively; the class's own checks (``__post_init__``) run."""
    if not isinstance(d, dict):
        raise InputError(where, f"{prefix.rstrip('.') or 'settings'}: expected a mapping, got {type(d).__name__}")
    hints = _hints(cls)
    unknown = sorted(set(d) - set(hints))
    if unknown:
        raise InputError(where, f"unknown setting(s) {', '.join(prefix + k for k in unknown)}")
    kw = {k: _coerce(v, hints[k], where, prefix + k) for k, v in d.items()}
    try:
        return cls(**kw)
    except (TypeError, ValueError) as e:
        raise InputError(where, f"invalid {prefix.rstrip('.') or 'settings'}: {e}") from None


@cache
def _hints(cls: type) -> dict[str, Any]:
    hints = typing.get_type_hints(cls)
    return {f.name: hints[f.name] for f in dataclasses.fields(cls) if f.init}


def _coerce(v: Any, hint: Any, where: object, key: str) -> Any:
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        if v is None and type(None) in args:
            return None
        inner = [a for a in args if a is not type(None)]
        errors = []
        for a in inner:
            try:
                return _coerce(v, a, where, key)
            except InputError as e:
                errors.append(e)
        raise errors[0]
    if dataclasses.is_dataclass(hint):
        return v if isinstance(v, hint) else from_dict(hint, v, where, key + ".")
    if origin in (list, tuple):
        if not isinstance(v, (list, tuple)):
            raise InputError(where, f"{key}: expected a list, got {v!r}")
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(v) != len(args):
                raise InputError(where, f"{key}: expected {len(args)} values, got {len(v)}")
            return tuple(_coerce(x, a, where, f"{key}[{i}]") for i, (x, a) in enumerate(zip(v, args)))
        item = args[0] if args else Any
        out = [_coerce(x, item, where, f"{key}[{i}]") for i, x in enumerate(v)]
        return tuple(out) if origin is tuple else out
    if origin is dict or hint is dict or hint is Any:
        return v
    if hint is bool:
        if not isinstance(v, bool):
            raise InputError(where, f"{key}: expected true or false, got {v!r}")
        return v
    if hint is int:
        if isinstance(v, bool) or not isinstance(v, int):
            raise InputError(where, f"{key}: expected an integer, got {v!r}")
        return v
    if hint is float:
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise InputError(where, f"{key}: expected a number, got {v!r}")
        return float(v)
    if hint is str:
        if not isinstance(v, str):
            raise InputError(where, f"{key}: expected a string, got {v!r}")
        return v
    if hint is Path:
        return Path(v)
    return v


# --- help from the class source ------------------------------------------------------------------------
@cache
def field_docs(cls: type) -> dict[str, str]:
    """Each field's comment in the class source: its trailing ``# ...`` or the comment lines just above."""
    try:
        source = inspect.getsource(cls)
    except (OSError, TypeError):
        return {}
    docs: dict[str, str] = {}
    above: list[str] = []
    for line in source.splitlines()[1:]:
        text = line.strip()
        if text.startswith("#"):
            above.append(text.lstrip("# ").rstrip())
            continue
        m = re.match(r"(\w+)\s*:", text)
        if m and not text.startswith(("def ", "@")):
            trailing = _trailing_comment(line)
            doc = trailing or " ".join(a for a in above if not a.startswith("---"))
            if doc:
                docs[m.group(1)] = doc
        above = []
    return docs


def _trailing_comment(line: str) -> str:
    try:
        for tok in tokenize.generate_tokens(io.StringIO(line.strip() + "\n").readline):
            if tok.type == tokenize.COMMENT:
                return tok.string.lstrip("# ").rstrip()
    except (tokenize.TokenError, IndentationError):
        pass
    return ""


# --- argparse ------------------------------------------------------------------------------------------
def _flag_type(hint: Any):
    """(argparse type, metavar, is_bool) for a field hint; None for fields without a flag (nested, dict)."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        inner = [a for a in args if a is not type(None)]
        return _flag_type(inner[0]) if len(inner) == 1 else None
    if hint is bool:
        return None, None, True
    if hint in (int, float, str):
        return hint, None, False
    if origin in (list, tuple) and args:
        item = args[0]
        if item not in (int, float, str) or any(a not in (item, Ellipsis) for a in args):
            return None
        n = len(args) if origin is tuple and args[-1] is not Ellipsis else None

        def parse(text: str):
            parts = [p.strip() for p in text.split(",") if p.strip()]
            if n is not None and len(parts) != n:
                raise argparse.ArgumentTypeError(f"expected {n} comma-separated values, got {text!r}")
            try:
                return [item(p) for p in parts]
            except ValueError:
                raise argparse.ArgumentTypeError(
                    f"expected comma-separated {item.__name__} values, got {text!r}"
                ) from None

        parse.__name__ = f"comma-separated {item.__name__}"
        return parse, "A,B" if n == 2 else "A,B,...", False
    return None


def add_settings_arguments(
    parser: argparse.ArgumentParser,
    cls: type,
    base: Any | None = None,
    names: dict[str, str] | None = None,
    exclude: tuple[str, ...] = (),
    title: str = "settings",
    base_name: str = "",
) -> None:
    """Add one flag per flag-able field of ``cls`` (plus --config, --set, --print-config).

    ``base``: the settings the defaults in the help come from (``base_name`` says where they come from,
    e.g. "the cpu preset"); ``names``: field -> flag name where they differ (``{"num_workers": "workers"}``;
    a tuple adds aliases after the first name);
    ``exclude``: fields without a flag. Given flags land in the namespace as ``settings.<field>``.
    """
    names = names or {}
    docs = field_docs(cls)
    g = parser.add_argument_group(
        title, f"(any of them also through --config or --set; defaults: {base_name})" if base_name else None
    )
    for f in dataclasses.fields(cls):
        if f.name in exclude or not f.init:
            continue
        kind = _flag_type(_hints(cls)[f.name])
        if kind is None:
            continue
        typ, metavar, is_bool = kind
        spelled = names.get(f.name, f.name)
        flags = ["--" + n.replace("_", "-") for n in ((spelled,) if isinstance(spelled, str) else spelled)]
        flag = flags[0]
        default = (
            getattr(base, f.name) if base is not None else (f.default if f.default is not dataclasses.MISSING else None)
        )
        shown = ",".join(map(str, default)) if isinstance(default, (list, tuple)) else default
        help_ = (docs.get(f.name, "") + ("" if default is None else f" (default: {shown})")).strip()
        dest = f"settings.{f.name}"
        if is_bool:
            g.add_argument(
                *flags, dest=dest, action=argparse.BooleanOptionalAction, default=argparse.SUPPRESS, help=help_
            )
        else:
            g.add_argument(
                *flags,
                dest=dest,
                type=typ,
                metavar=metavar or flag[2:].upper().replace("-", "_"),
                default=argparse.SUPPRESS,
                help=help_.replace("%", "%%"),
            )
    add_config_arguments(parser)


def add_config_arguments(parser: argparse.ArgumentParser) -> None:
    g = parser.add_argument_group("config")
    g.add_argument(
        "--config",
        type=Path,
        default=None,
        metavar="FILE",
        help="settings file (YAML or JSON, e.g. a run's own written config)",
    )
    g.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="dotted override, repeatable (e.g. --set mapper.feature_dim=64; null for None)",
    )
    g.add_argument("--print-config", action="store_true", help="print the resolved settings as YAML and exit")


def from_preset(presets: dict, name: str, stage: str, **overrides) -> Any:
    """The settings of preset ``name`` (``presets``: name -> factory of the settings dataclass), with its
    ``preset_name`` set and ``overrides``; ValueError naming the ``stage`` for an unknown name."""
    if name not in presets:
        raise ValueError(f"unknown {stage} preset {name!r}; choose from {sorted(presets)}")
    return dataclasses.replace(presets[name](), preset_name=name, **overrides)


def add_preset_argument(parser: argparse.ArgumentParser, presets: dict, help_: str, default: str = "cpu") -> None:
    """``--preset NAME``: the stage's base settings (checked by :func:`preset_base`, a one-line refusal)."""
    parser.add_argument(
        "--preset", default=default, metavar="|".join(sorted(presets)), help=f"{help_} (default: {default})"
    )


def preset_base(cls: type, args: argparse.Namespace) -> Any:
    """``cls.preset(args.preset)``, the base every other source overrides; an unknown name is an InputError."""
    try:
        return cls.preset(args.preset)
    except ValueError as e:
        raise InputError("--preset", str(e)) from None


def given_flags(args: argparse.Namespace) -> dict[str, Any]:
    """{field: value} of the settings flags given on the command line."""
    return {k.split(".", 1)[1]: v for k, v in vars(args).items() if k.startswith("settings.")}


def load_file(path: Path) -> dict:
    """A YAML or JSON settings file as a dict (InputError naming the file)."""
    from omegaconf import OmegaConf  # lazy: OmegaConf (0.3 s); `snapseg --help` reaches this module
    from omegaconf.errors import OmegaConfBaseException

    if not Path(path).is_file():
        raise InputError(path, "settings file does not exist")
    try:
        if Path(path).suffix.lower() == ".json":
            d = json.loads(Path(path).read_text())
        else:
            d = OmegaConf.to_container(OmegaConf.load(path), resolve=True)
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, OmegaConfBaseException, ValueError) as e:
        raise InputError(path, f"not a readable YAML/JSON settings file: {str(e).splitlines()[0]}") from None
    if not isinstance(d, dict):
        raise InputError(path, "a settings file must hold a mapping of setting names to values")
    return d


def _merge(base: dict, over: dict) -> dict:
    out = dict(base)
    for k, v in over.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def dotted(items: list[str]) -> dict:
    """``["a.b=1", "c=[1, 2]"]`` -> ``{"a": {"b": 1}, "c": [1, 2]}`` (YAML values)."""
    from omegaconf import OmegaConf  # lazy: OmegaConf (0.3 s); `snapseg --help` reaches this module
    from omegaconf.errors import OmegaConfBaseException

    for it in items:
        if "=" not in it:
            raise InputError("--set", f"expected KEY=VALUE, got {it!r}")
    try:
        return OmegaConf.to_container(OmegaConf.from_dotlist(list(items)), resolve=True)
    except (OmegaConfBaseException, ValueError) as e:
        raise InputError("--set", str(e).splitlines()[0]) from None


def resolve(cls: type, args: argparse.Namespace, base: Any, file_key: str | None = None) -> Any:
    """The stage's settings: ``base`` < ``--config`` < flags < ``--set`` (see the module docstring).
    ``file_key``: a config file may hold the settings under this key (a run's report embeds them)."""
    d = to_dict(base)
    if getattr(args, "config", None) is not None:
        loaded = load_file(args.config)
        if file_key and file_key in loaded and isinstance(loaded[file_key], dict):
            loaded = loaded[file_key]
        d = _merge(d, loaded)
        where: object = args.config
    else:
        where = None
    d = _merge(d, given_flags(args))
    d = _merge(d, dotted(getattr(args, "set", []) or []))
    return from_dict(cls, d, where)


def dump(settings: Any) -> str:
    """Settings as YAML (accepted back by --config)."""
    from omegaconf import OmegaConf  # lazy: OmegaConf (0.3 s); `snapseg --help` reaches this module

    return OmegaConf.to_yaml(OmegaConf.create(to_dict(settings)))
