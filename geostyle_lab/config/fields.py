"""The field kinds of the config sections (pydantic-checked types, choices, ranges), the
user-YAML reader, and :func:`section`, the decorator that makes a section and turns its
refusals into one-line :class:`~geostyle_lab.errors.ConfigError` s."""

from __future__ import annotations

import contextvars
import functools
import re
from pathlib import Path
from typing import Annotated, Literal

import pydantic
import pydantic.dataclasses
import yaml
from pydantic import AfterValidator, BeforeValidator, Field

from geostyle_lab.errors import ConfigError


# --- field types: what a value must be, checked by pydantic -------------------------------------
def _not_bool(value):
    """YAML and Python booleans are ints to pydantic's lax mode; a number field refuses them."""
    if isinstance(value, bool):
        raise ValueError("must be a number, not true/false")
    return value


def _word(value):
    """YAML reads ``off``/``on`` as booleans; a choice field takes them back as words."""
    if isinstance(value, bool):
        return "on" if value else "off"
    return value


#: How deeply a YAML config or manifest may nest (its own layout needs 3 levels; more is refused).
MAX_YAML_DEPTH = 32


class _UserYamlLoader(yaml.SafeLoader):
    """``yaml.SafeLoader`` for files a user gives: no aliases (an alias bomb expands to billions of
    nodes once walked), no nesting deeper than :data:`MAX_YAML_DEPTH`, no key given twice in one
    mapping (YAML keeps the last one silently). Each refusal is a :class:`ConfigError`."""

    source = "config"

    def __init__(self, stream):
        super().__init__(stream)
        self._depth = 0

    def compose_node(self, parent, index):
        if self.check_event(yaml.AliasEvent):
            mark = self.peek_event().start_mark
            raise ConfigError(f"{self.source}: line {mark.line + 1}: YAML aliases (*name) are not supported "
                              "here; write the value out")
        self._depth += 1
        try:
            if self._depth > MAX_YAML_DEPTH:
                mark = self.peek_event().start_mark
                raise ConfigError(f"{self.source}: line {mark.line + 1}: nested more than {MAX_YAML_DEPTH} "
                                  "levels deep")
            return super().compose_node(parent, index)
        finally:
            self._depth -= 1

    def construct_mapping(self, node, deep=False):
        seen = set()
        for key_node, _ in node.value:
            key = self.construct_object(key_node, deep=True)
            try:
                duplicate = key in seen
                seen.add(key)
            except TypeError:  # an unhashable key: refused by the caller's own checks
                continue
            if duplicate:
                raise ConfigError(f"{self.source}: line {key_node.start_mark.line + 1}: key {key!r} is given "
                                  "twice in one mapping")
        return super().construct_mapping(node, deep=deep)


def load_user_yaml(text: str, source: str):
    """Parse the YAML ``text`` of a user's file named ``source`` with :class:`_UserYamlLoader`;
    ``yaml.YAMLError`` for malformed YAML, :class:`ConfigError` for what the loader refuses."""
    loader = type("Loader", (_UserYamlLoader,), {"source": source})
    try:
        return yaml.load(text, Loader=loader)  # noqa: S506 - a SafeLoader subclass
    except RecursionError:
        raise ConfigError(f"{source}: nested too deeply") from None


def read_user_yaml(path: Path, what: str):
    """The parsed YAML of the user's file ``path`` (a ``what``: "manifest", "config file"), every
    failure to read or parse it a one-line :class:`ConfigError` naming the file."""
    try:
        return load_user_yaml(path.read_text(encoding="utf-8"), str(path))
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: not a text (UTF-8) YAML {what}") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read the {what} ({exc.strerror or exc})") from None
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML ({str(exc).splitlines()[0]})") from None


def _sequence(value):
    """``"(0, 40)"`` and ``"0, 40"`` (a ``--set`` value YAML leaves a string) as a list."""
    if isinstance(value, str):
        text = value.strip()
        if text.startswith("(") and text.endswith(")"):
            text = text[1:-1]
        try:
            return [yaml.safe_load(v) for v in text.split(",")] if "," in text else value
        except yaml.YAMLError:
            return value
    return value


def _part_ids(value):
    """``3`` → ``[3]``, ``"1,3"`` / ``"1 3"`` → ``[1, 3]``."""
    if isinstance(value, int) and not isinstance(value, bool):
        return [value]
    if isinstance(value, str):
        return value.replace(",", " ").split()
    return value


def _non_blank(value: str) -> str:
    if not value.strip():
        raise ValueError("must be a non-empty string")
    return value


def _non_empty(value: list) -> list:
    if not value:
        raise ValueError("must list at least one part id")
    return value


def _ordered(lo: float, hi: float):
    def check(value: tuple[float, float]) -> tuple[float, float]:
        if not lo <= value[0] <= value[1] <= hi:
            raise ValueError(f"need {lo:g} <= low <= high <= {hi:g} (degrees)")
        return value

    return check


def _cage_bounds(value: tuple[float, float, float]) -> tuple[float, float, float]:
    if not value[0] > 1.0 or not min(value[1:]) > 0.0:
        raise ValueError("expected (s_max > 1, angle_max > 0, t_max > 0), or null")
    return value


def _part_count(value):
    if isinstance(value, str) and value.strip().lower() == "auto":
        return "auto"
    if isinstance(value, float) and value.is_integer():
        value = int(value)
    if isinstance(value, str) and value.strip().isdigit():
        value = int(value)
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"expected a positive integer or 'auto', got {value!r}")
    return value


def _device(value: str) -> str:
    if not re.fullmatch(r"cpu|cuda(:\d+)?", value):
        raise ValueError("expected cpu, cuda or cuda:N")
    return value


#: Allowed values that components check too (guidance.sds, guidance.sdxl, guidance.reference).
SDS_WEIGHTINGS = ("1-alpha_bar", "uniform", "sqrt_alpha_bar_1m")
SDS_REDUCTIONS = ("mean", "sum", "batch_mean")
CFG_FORMS = ("official", "standard")
ENCODER_MODES = ("approx", "vae")
REFERENCE_SPACES = ("pixel", "latent")


def Choice(*values: str):  # noqa: N802 (a type, spelled like one)
    """One of ``values`` (a YAML ``on``/``off`` boolean counts as the word)."""
    return Annotated[Literal[values], BeforeValidator(_word)]


def IntIn(lo: int, hi: int):  # noqa: N802
    """An integer in ``[lo, hi]`` (``5.0`` is 5; ``5.5`` and ``true`` are refused)."""
    return Annotated[int, Field(ge=lo, le=hi), BeforeValidator(_not_bool)]


def DegreeRange(lo: float, hi: float):  # noqa: N802
    """``(low, high)`` in degrees within ``[lo, hi]``."""
    return Annotated[tuple[Real, Real], BeforeValidator(_sequence), AfterValidator(_ordered(lo, hi))]


#: A finite number (every float field refuses NaN and ±inf: ``allow_inf_nan=False``).
Real = Annotated[float, BeforeValidator(_not_bool)]
NonNegative = Annotated[Real, Field(ge=0.0)]
Positive = Annotated[Real, Field(gt=0.0)]
Fraction = Annotated[Real, Field(gt=0.0, le=1.0)]
Text = Annotated[str, AfterValidator(_non_blank)]
Device = Annotated[str, AfterValidator(_device)]
PartCount = Annotated[int | str, BeforeValidator(_part_count)]
PartIds = Annotated[list[Annotated[int, Field(ge=0), BeforeValidator(_not_bool)]],
                    BeforeValidator(_part_ids), AfterValidator(_non_empty)]
Colour = Annotated[tuple[Annotated[Real, Field(ge=0.0, le=1.0)], Annotated[Real, Field(ge=0.0, le=1.0)],
                         Annotated[Real, Field(ge=0.0, le=1.0)]], BeforeValidator(_sequence)]
BlurRange = Annotated[tuple[Annotated[Real, Field(ge=0.0, le=0.5)], Annotated[Real, Field(ge=0.0, le=0.5)]],
                      BeforeValidator(_sequence)]
CageBounds = Annotated[tuple[Real, Real, Real], BeforeValidator(_sequence), AfterValidator(_cage_bounds)]

_PYDANTIC = pydantic.ConfigDict(extra="forbid", allow_inf_nan=False, coerce_numbers_to_str=True)


def _one_line(exc: pydantic.ValidationError, source: str, section: str | None = None) -> ConfigError:
    """The first of pydantic's errors as one line, e.g.
    ``--set cages.aux_radius=-1.0: must be greater than 0``."""
    err = exc.errors(include_url=False)[0]
    loc = ".".join(str(p) for p in (section, *err["loc"]) if p is not None and not isinstance(p, int))
    message = err["msg"].removeprefix("Value error, ")
    if err["type"] == "unexpected_keyword_argument":
        return ConfigError(f"{source}: unknown config key {loc!r}")
    if err["type"] == "missing":
        return ConfigError(f"{source} {loc}: expected more values")
    message = message.replace("Input should be", "must be")
    return ConfigError(f"{source} {loc}={err['input']!r}: {message}")


#: Section class name -> its attribute in :class:`~geostyle_lab.config.StylizeConfig` (``"CageConfig"``
#: -> ``"cages"``), named in one-line errors; filled where the sections are composed.
SECTION_NAMES: dict[str, str] = {}


def section(cls):
    """A pydantic dataclass whose refusals are one-line :class:`ConfigError` s."""
    cls = pydantic.dataclasses.dataclass(cls, config=_PYDANTIC)
    init = cls.__init__

    @functools.wraps(init)
    def __init__(self, *args, **kwargs):  # noqa: N807
        try:
            init(self, *args, **kwargs)
        except pydantic.ValidationError as exc:
            raise _one_line(exc, _SOURCE.get(), SECTION_NAMES.get(cls.__name__)) from None

    cls.__init__ = __init__
    return cls


#: The ``source`` named in one-line errors while :meth:`StylizeConfig.override` builds a section.
_SOURCE: contextvars.ContextVar[str] = contextvars.ContextVar("config_source", default="config")

