"""Command-line options bound to config dataclass fields.

A default lives in one place, the config dataclass (or a stage's named presets): an option
bound to a field defaults to "not given", `--help` shows the dataclass's value for every
preset, and `configure` writes the given values into the preset the user picked. Values are
checked by the dataclass itself (its `__post_init__`), so the command line, a `--config` file
and a Python caller meet the same rules.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import re
import sys
from typing import Any, Mapping

import click

from .errors import InputError

# px: larger image sizes are a typo (and a renderer or network would not fit in memory)
MAX_SIDE = 8192


class FiniteRange(click.FloatRange):
    """click.FloatRange that also refuses NaN and infinities (NaN passes every range check)."""

    name = "float"  # the metavar: FLOAT

    def _describe_range(self) -> str:
        if self.min is None and self.max is None:
            return "finite"
        return super()._describe_range()

    def convert(self, value, param, ctx):
        number = super().convert(value, param, ctx)
        if not math.isfinite(number):
            self.fail(f"{value!r} is not a finite number", param, ctx)
        return number


class ImageSize(click.ParamType):
    """WIDTHxHEIGHT in pixels, each in min_side..MAX_SIDE; converts to (width, height)."""

    name = "size"

    def __init__(self, min_side: int = 1):
        self.min_side = min_side

    def get_metavar(self, param, ctx=None) -> str:
        return "WxH"

    def convert(self, value, param, ctx):
        if isinstance(value, tuple):
            return value
        try:
            w, h = (int(x) for x in str(value).lower().split("x"))
        except ValueError:
            self.fail(f"{value!r}: expected WIDTHxHEIGHT, e.g. 640x384", param, ctx)
        if not (self.min_side <= w <= MAX_SIDE and self.min_side <= h <= MAX_SIDE):
            self.fail(
                f"{value!r}: width and height must be in {self.min_side}..{MAX_SIDE}", param, ctx
            )
        return w, h


# nan and inf parse, to be refused as not finite (a clearer message than "not a number")
NUMBER = re.compile(r"[+-]?((\d+\.?\d*|\.\d+)(e[+-]?\d+)?|nan|inf|infinity)", re.IGNORECASE)


MIN_SCENE_SIDE = 32  # px: a synthetic image smaller than this has nothing for SIFT to find


class LensModel(click.ParamType):
    """MODEL:C1,C2,... -> (model, coefficients): a lens model of camera_models.MODELS with its
    number of finite coefficients (whether it is monotonic over the image depends on K: checked
    where the camera is made)."""

    name = "lens"

    def convert(self, value, param, ctx):
        if isinstance(value, tuple):
            return value
        from .camera_models import MODELS

        model, _, text = str(value).partition(":")
        if model not in MODELS:
            self.fail(
                f"{value!r}: unknown model '{model}' (one of {', '.join(MODELS)})", param, ctx
            )
        # a decimal number each, as JSON writes them: Python's float() also takes 1_0 (= 10)
        numbers = text.split(",") if text else []
        if not all(NUMBER.fullmatch(c.strip()) for c in numbers):
            self.fail(f"{value!r}: coefficients are numbers separated by commas", param, ctx)
        coeffs = tuple(float(c) for c in numbers)
        names = MODELS[model]
        if len(coeffs) != len(names) or not all(math.isfinite(c) for c in coeffs):
            self.fail(
                f"{value!r}: {model} takes {len(names)} finite coefficients "
                f"({', '.join(names) or 'none'})",
                param,
                ctx,
            )
        return model, coeffs


def assignments(items: tuple[str, ...] | list[str], option: str = "--set") -> dict[str, Any]:
    """`FIELD=VALUE` items (dotted fields: model.encoder_depth=18) as a nested dict; VALUE is
    JSON (18, 1e-4, true, null, [0, 1]) or else a plain string (cuda:1). InputError naming the
    option and the item when one is not FIELD=VALUE."""
    out: dict[str, Any] = {}
    for item in items:
        path, eq, text = item.partition("=")
        if not eq or not path or any(not part.isidentifier() for part in path.split(".")):
            raise InputError(option, item, "expected FIELD=VALUE, e.g. model.encoder_depth=18")
        try:
            value = json.loads(text)
        except ValueError:
            value = text
        *parents, leaf = path.split(".")
        node = out
        for part in parents:
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise InputError(option, item, f"{part} is set to a value and has fields too")
        node[leaf] = value
    return out


def apply_assignments(cfg: Any, values: Mapping[str, Any], where: str = "") -> Any:
    """A copy of the (frozen, nested) dataclass with the fields of `values` (nested, as
    `assignments` or a JSON config file gives them) set, each checked against its field's
    annotation (`typed`). ValueError naming the field that is unknown or of the wrong type; the
    dataclasses' own range checks follow. The one parser of every `--set`, `--config` and
    config.json, for the pipeline and for training alike."""
    if not isinstance(values, Mapping):
        raise ValueError(
            f"{where.rstrip('.') or 'config'}: expected a JSON object of {type(cfg).__name__} "
            f"fields, got {type(values).__name__}"
        )
    fields = getattr(cfg, "__dataclass_fields__", {})
    out: dict[str, Any] = {}
    for key, value in values.items():
        if key not in fields:
            raise ValueError(
                f"{where}{key}: not a field of {type(cfg).__name__} (its fields: "
                f"{', '.join(fields)})"
            )
        current = getattr(cfg, key)
        if dataclasses.is_dataclass(current):
            if not isinstance(value, Mapping):
                raise ValueError(
                    f"{where}{key}: has fields; set one of them, e.g. {where}{key}."
                    f"{next(iter(current.__dataclass_fields__))}=..."
                )
            out[key] = apply_assignments(current, value, f"{where}{key}.")
            continue
        out[key] = typed(value, fields[key].type, current, f"{where}{key}")
    return dataclasses.replace(cfg, **out) if out else cfg


def typed(value: Any, annotation: Any, current: Any, name: str) -> Any:
    """`value` (JSON: numbers, strings, lists, null) as a field annotated `annotation` holds it
    (`float | None`, `tuple[int, ...]`, `tuple[int, int]`): ints pass for floats, lists for
    tuples (of the annotation's length unless it has `...`), null only where it says None.
    ValueError naming the field otherwise. A field without a readable annotation takes its
    current value's type."""
    text = annotation if isinstance(annotation, str) else getattr(annotation, "__name__", "")
    parts = [p.strip() for p in text.split("|")]
    optional = "None" in parts
    base = next((p for p in parts if p != "None"), "") or type(current).__name__
    if value is None:
        if optional:
            return None
        raise ValueError(f"{name}: expected {base}, got None")
    if base.startswith("tuple"):
        inner = [t.strip() for t in base[base.find("[") + 1 : base.rfind("]")].split(",")]
        free = "..." in inner or inner == [""]
        ok = isinstance(value, (list, tuple)) and (free or len(value) == len(inner))
        if not ok:
            want = "a list" if free else f"a list of {len(inner)} values"
            raise ValueError(f"{name}: expected {want}, got {value!r}")
        return tuple(_scalar(v, inner[0] or "float", name) for v in value)
    return _scalar(value, base, name)


def _scalar(value: Any, kind: str, name: str) -> Any:
    number = isinstance(value, (int, float)) and not isinstance(value, bool)
    checks = {
        "float": number,
        "int": isinstance(value, int) and not isinstance(value, bool),
        "bool": isinstance(value, bool),
        "str": isinstance(value, str),
    }
    if kind in checks and not checks[kind]:
        raise ValueError(f"{name}: expected {kind}, got {value!r}")
    return float(value) if kind == "float" else value


def stacked(*decorators):
    """One decorator applying `decorators` as if written one above the other (the first listed is
    the outermost, and --help lists their options in that order)."""

    def apply(fn):
        for d in reversed(decorators):
            fn = d(fn)
        return fn

    return apply


def set_option(fn, *, example: str):
    """The repeatable `--set FIELD=VALUE` of a pipeline verb (applied after --preset and the
    options; docs/pipeline.md lists the fields)."""
    return click.option(
        "--set",
        "sets",
        multiple=True,
        metavar="FIELD=VALUE",
        help=f"Any config field, e.g. {example}.",
    )(fn)


class Both(click.ParamType):
    """One value for two fields (a tuple field option): `--encoder-depth 18` sets the depth and
    the pose encoders."""

    def __init__(self, inner: click.ParamType, cast=lambda v: v):
        self.inner, self.cast, self.name = inner, cast, inner.name

    def get_metavar(self, param, ctx=None) -> str | None:
        return self.inner.get_metavar(param, ctx) if ctx is not None else None

    def convert(self, value, param, ctx):
        if isinstance(value, tuple):
            return value
        v = self.cast(self.inner.convert(value, param, ctx))
        return v, v


def get_field(cfg: Any, path: str) -> Any:
    """cfg.a.b for path 'a.b'."""
    for name in path.split("."):
        cfg = getattr(cfg, name)
    return cfg


def set_fields(cfg: Any, values: Mapping[str, Any]) -> Any:
    """A copy of the (frozen, nested) dataclass with the dotted fields set; the dataclasses'
    own checks run on the result (ValueError)."""
    top: dict[str, Any] = {}
    nested: dict[str, dict[str, Any]] = {}
    for path, value in values.items():
        head, _, rest = path.partition(".")
        if rest:
            nested.setdefault(head, {})[rest] = value
        else:
            top[head] = value
    for head, sub in nested.items():
        top[head] = set_fields(getattr(cfg, head), sub)
    return dataclasses.replace(cfg, **top) if top else cfg


class ConfigOption(click.Option):
    """A click option that sets `field` (dotted; a tuple of fields for a tuple value) of the
    config named `root`; None (not given) keeps the preset's value."""

    def __init__(
        self,
        param_decls,
        *,
        field: str | tuple[str, ...],
        presets: Mapping[str, Any],
        root: str = "cfg",
        none: str = "none",
        sep: str = " ",
        **kw,
    ):
        self.field, self.root = field, root
        if not kw.get("is_flag"):  # a plain flag is off unless given; --x/--no-x pairs show theirs
            kw["help"] = f"{kw.get('help', '')} [{_defaults(presets, field, none, sep)}]".strip()
        super().__init__(param_decls, default=None, **kw)


def config_option(
    *decls: str,
    field: str | tuple[str, ...],
    presets: Mapping[str, Any] | Any,
    root: str = "cfg",
    none: str = "none",
    sep: str = " ",
    **kw,
):
    """click.option bound to a config field. presets: {name: config} (the first is the default),
    or one config. none: how --help shows a default of None (e.g. 'adaptive', 'off'); sep: between
    the values of a tuple of fields."""
    if not isinstance(presets, Mapping):
        presets = {"": presets}
    return click.option(
        *decls, cls=ConfigOption, field=field, presets=presets, root=root, none=none, sep=sep, **kw
    )


def config_options(presets: Mapping[str, Any] | Any, table: Mapping[str, tuple]):
    """The config options of a command, declared as a table: {"--flag [param]": (field, type or
    None, help[, {more click.option keywords}])}, listed in --help in the table's order."""
    options = []
    for decls, (field, kind, text, *more) in table.items():
        extra = {**(more[0] if more else {}), **({"type": kind} if kind is not None else {})}
        options.append(
            config_option(*decls.split(), field=field, presets=presets, help=text, **extra)
        )
    return stacked(*options)


def _blame(base: Any, flags: dict[str, dict[str, Any]], exc: ValueError) -> str:
    """The error of options that the dataclass refuses together, naming the one that it refuses
    alone (--size, not --epochs, --lr, --size), or all of them when none fails alone."""
    for flag, values in flags.items():
        try:
            set_fields(base, values)
        except ValueError as alone:
            return f"{flag}: {alone}"
    return f"{', '.join(flags)}: {exc}"


def configure(ctx: click.Context, bases: Mapping[str, Any]) -> dict[str, Any]:
    """Each root config of `bases` with the ConfigOptions the user gave; a value the dataclass
    refuses is a usage error (exit 2) naming the option."""
    given: dict[str, dict[str, Any]] = {}
    flags: dict[str, dict[str, dict[str, Any]]] = {}  # root -> flag -> its fields
    for p in ctx.command.params:
        if isinstance(p, ConfigOption) and ctx.params.get(p.name) is not None:
            fields = p.field if isinstance(p.field, tuple) else (p.field,)
            values = ctx.params[p.name] if isinstance(p.field, tuple) else (ctx.params[p.name],)
            given.setdefault(p.root, {}).update(zip(fields, values))
            flags.setdefault(p.root, {})[p.opts[0]] = dict(zip(fields, values))
    out = dict(bases)
    for root, values in given.items():
        try:
            out[root] = set_fields(bases[root], values)
        except ValueError as exc:
            raise click.UsageError(_blame(bases[root], flags[root], exc)) from None
    sets = ctx.params.get("sets") or ()
    if sets:
        try:
            nested = assignments(sets)
        except InputError as exc:
            raise click.UsageError(str(exc)) from None
        routed: dict[str, dict[str, Any]] = {}
        # 'calibration.x' goes to the calibration root where there is one
        for key, value in nested.items():
            root = (
                key
                if key in out and key != "cfg" and isinstance(value, Mapping)
                else "cfg"
                if "cfg" in out
                else next(iter(out))
            )
            routed.setdefault(root, {}).update(value if root == key else {key: value})
        for root, values in routed.items():
            try:
                out[root] = apply_assignments(
                    out[root],
                    values,
                    "calibration." if root == "calibration" and "cfg" in out else "",
                )
            except (ValueError, TypeError) as exc:
                raise click.UsageError(f"--set {' '.join(sets)}: {exc}") from None
    return out


def _defaults(presets: Mapping[str, Any], field: str | tuple[str, ...], none: str, sep: str) -> str:
    """'0.01', or '16; paper: 0' when presets differ."""
    shown = {name: _show(cfg, field, none, sep) for name, cfg in presets.items()}
    first, *_ = shown.values()
    rest = [f"{name}: {text}" for name, text in list(shown.items())[1:] if text != first]
    return "; ".join([first, *rest])


def _show(cfg: Any, field: str | tuple[str, ...], none: str, sep: str) -> str:
    values = (
        [get_field(cfg, f) for f in field] if isinstance(field, tuple) else [get_field(cfg, field)]
    )
    return sep.join(_text(v, none) for v in values)


def _text(value: Any, none: str) -> str:
    if value is None or value == "":
        return none
    if isinstance(value, bool):
        return "on" if value else "off"
    if isinstance(value, float):
        return f"{value:g}"
    return str(value)


# the library's keyword for what the CLI names otherwise
ALIASES = {"pseudo_dir": "pseudo", "out_dir": "out", "views_dir": "out"}


def as_flags(exc: InputError) -> InputError:
    """`exc` as the command line says it: an error that names a config field (batch_size,
    model.num_views) or a library keyword (pseudo_dir, run) names the option that sets it in
    the running command (--batch-size, --pseudo, --run); anything else is left as it is."""
    ctx = click.get_current_context(silent=True)
    if ctx is None:
        return exc
    flags = {}
    for p in ctx.command.params:
        if isinstance(p, click.Argument):
            flags[p.name] = p.human_readable_name
            continue
        flag = next((o for o in p.opts if o.startswith("--")), p.opts[0])
        flags[p.name] = flag
        if isinstance(p, ConfigOption):
            for f in p.field if isinstance(p.field, tuple) else (p.field,):
                flags.setdefault(f, flag)
    flag = lambda name: flags.get(ALIASES.get(name, name), name)  # noqa: E731
    if flag(exc.file) == exc.file and flag(exc.field) == exc.field:
        return exc
    return type(exc)(flag(exc.file), flag(exc.field), exc.reason)


def handles_errors(fn):
    """InputError: one line on stderr, exit 2 (nothing was written). OSError while writing
    results (a full disk): one line, exit 1."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except InputError as exc:
            click.echo(f"error: {as_flags(exc)}", err=True)
            sys.exit(2)
        except OSError as exc:
            where = f"{exc.filename}: " if exc.filename else ""
            click.echo(f"error: {where}{exc.strerror or exc}", err=True)
            sys.exit(1)
        # Ctrl-C, or SIGTERM (_terminate): the locks are released on the way out
        except KeyboardInterrupt:
            click.echo(
                "error: interrupted; what was finished is kept, and a rerun goes on from it",
                err=True,
            )
            sys.exit(130)

    return wrapper
