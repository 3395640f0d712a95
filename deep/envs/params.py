"""Perturbable physical parameters: validation and the XML edits that realise them.

Everything here is a pure function of an XML tree and a float: a perturbation edits a copy of the
pristine dm_control model XML, and the shell compiles the result into a new Physics. The edits are
the Real-World RL Suite's (the paper's Tables 3 and 4; docs/envs.md).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass

from lxml import etree

XmlEdit = Callable[[etree._Element, float], None]


@dataclass(frozen=True)
class Parameter:
    """A physical model parameter that a perturbation or randomization may set.

    ``strictly_positive`` is the physical validity rule: lengths, masses and densities must be > 0,
    frictions only >= 0.
    """

    name: str
    nominal: float
    strictly_positive: bool
    edit: XmlEdit

    def check(self, value: float, argument: str) -> float:
        """Returns ``value`` as a float, or raises ValueError naming ``argument`` if it is invalid."""
        try:
            value = float(value)
        except (TypeError, ValueError):
            raise ValueError(f"{argument}: {self.name} must be a number, got {value!r}") from None
        if not math.isfinite(value):
            raise ValueError(f"{argument}: {self.name} must be finite, got {value}")
        if self.strictly_positive and value <= 0:
            raise ValueError(f"{argument}: {self.name} must be > 0, got {value}")
        if value < 0:
            raise ValueError(f"{argument}: {self.name} must be >= 0, got {value}")
        return value


def _fmt(value: float) -> str:
    """Formats a float for MJCF without losing precision (repr is the shortest round-trip form)."""
    return repr(float(value))


def _one(root: etree._Element, xpath: str) -> etree._Element:
    """Returns the single element matching ``xpath``; a miss means dm_control's XML changed."""
    found = root.xpath(xpath)
    if len(found) != 1:
        raise RuntimeError(f"expected exactly one XML element at {xpath!r}, found {len(found)}")
    return found[0]


# --- cartpole -------------------------------------------------------------------------------------
_POLE_GEOM = "./default/default[@class='pole']/geom"


def set_pole_length(root: etree._Element, length: float) -> None:
    """Pole capsule from 0 to L along z; the suite scales the pole mass with length (L/10)."""
    geom = _one(root, _POLE_GEOM)
    geom.set("fromto", f"0 0 0 0 0 {_fmt(length)}")
    geom.set("mass", _fmt(length / 10))


def set_pole_mass(root: etree._Element, mass: float) -> None:
    """Pole mass m (applied after pole_length, so an explicit mass wins over L/10)."""
    _one(root, _POLE_GEOM).set("mass", _fmt(mass))


# --- walker ---------------------------------------------------------------------------------------
def set_torso_length(root: etree._Element, length: float) -> None:
    """Torso capsule half-length L; both thighs hang from the torso's bottom end at z = -L."""
    _one(root, ".//geom[@name='torso']").set("size", f"0.07 {_fmt(length)}")
    for thigh in ("right_thigh", "left_thigh"):
        body = _one(root, f".//body[@name='{thigh}']")
        x, y, _ = body.get("pos").split()
        body.set("pos", f"{x} {y} {_fmt(-length)}")


def set_walker_friction(root: etree._Element, friction: float) -> None:
    """Default geom friction "f .1 .1"; every walker geom and the floor inherit it."""
    _one(root, "./default/geom").set("friction", f"{_fmt(friction)} .1 .1")


# --- quadruped ------------------------------------------------------------------------------------
def set_torso_density(root: etree._Element, density: float) -> None:
    """Density of the torso ellipsoid (67.86 kg at the nominal 1000)."""
    _one(root, ".//geom[@name='torso']").set("density", _fmt(density))


def set_quadruped_friction(root: etree._Element, friction: float) -> None:
    """Toe-class friction f and floor friction "f .1 .1" (the suite's edit)."""
    _one(root, ".//default[@class='toe']/geom").set("friction", _fmt(friction))
    _one(root, ".//geom[@name='floor']").set("friction", f"{_fmt(friction)} .1 .1")


def validate_values(
    values: Mapping[str, float] | None, parameters: Mapping[str, Parameter], argument: str
) -> dict[str, float]:
    """Checks a ``{name: value}`` mapping against a domain's parameters; returns clean floats."""
    if values is None:
        return {}
    if not isinstance(values, Mapping):
        raise ValueError(f"{argument} must be a mapping of parameter name to value, got {values!r}")
    unknown(values, parameters, argument)
    return {name: parameters[name].check(value, argument) for name, value in values.items()}


def validate_ranges(
    ranges: Mapping[str, tuple[float, float]] | None, parameters: Mapping[str, Parameter], argument: str
) -> dict[str, tuple[float, float]]:
    """Checks a ``{name: (low, high)}`` mapping: both ends valid values and low <= high."""
    if ranges is None:
        return {}
    if not isinstance(ranges, Mapping):
        raise ValueError(f"{argument} must be a mapping of parameter name to (low, high), got {ranges!r}")
    unknown(ranges, parameters, argument)
    clean = {}
    for name, bounds in ranges.items():
        try:
            low, high = bounds
        except (TypeError, ValueError):
            raise ValueError(f"{argument}: {name} needs a (low, high) pair, got {bounds!r}") from None
        low, high = parameters[name].check(low, argument), parameters[name].check(high, argument)
        if low > high:
            raise ValueError(f"{argument}: {name} range must have low <= high, got ({low}, {high})")
        clean[name] = (low, high)
    return clean


def unknown(names: Mapping[str, object], parameters: Mapping[str, Parameter], argument: str) -> None:
    """Raises ValueError if ``names`` holds a parameter the domain does not have."""
    bad = sorted(set(names) - set(parameters))
    if bad:
        raise ValueError(f"{argument}: unknown parameter(s) {bad}; this domain has {sorted(parameters)}")


def edited_xml(pristine: bytes, parameters: Mapping[str, Parameter], values: Mapping[str, float]) -> bytes:
    """Returns the pristine XML with each given parameter's edit applied, in the domain's order.

    No values means the pristine bytes themselves, so the nominal task is exactly dm_control's.
    """
    if not values:
        return pristine
    root = etree.fromstring(pristine, etree.XMLParser(remove_blank_text=True))
    for name, parameter in parameters.items():  # fixed order: pole_length before pole_mass
        if name in values:
            parameter.edit(root, values[name])
    return etree.tostring(root)
