"""The scenario file's schema (``scenarios/astazero.yaml``): the intersection, the vehicles and their initial
state, the network model, the Monte-Carlo ranges, and the law section.

Shared by every consumer of a scenario: the controller service (its vehicle's entry and the law section), the
vehicle simulator (its vehicle's entry), and the tools (``cic sim``, ``cic demo``).  The law section is kept
as written: :meth:`services.controller.law.LawConfig.from_mapping` interprets it.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path as FsPath
from types import MappingProxyType
from typing import Any

from services.common.geometry import Intersection, read_yaml

__all__ = ["CommConfig", "MonteCarloSpec", "Scenario", "ScenarioError", "VehicleSpec"]


class ScenarioError(ValueError):
    """Invalid scenario file; names the file and the key."""

    def __init__(self, source: str, key: str, problem: str) -> None:
        super().__init__(f"{source}: {key}: {problem}")
        self.source = source
        self.key = key


@dataclass(frozen=True)
class VehicleSpec:
    whoami: str
    path: str
    length: float
    p0: float
    v0: float
    type: str = "car"
    automation: str = "autonomous"  # or "human"
    a_max: float = 2.0
    b_max: float = 4.0
    tau: float = 0.3
    speed_profile: tuple[tuple[float, float], ...] | None = None  # None: hold v0

    @property
    def human(self) -> bool:
        return self.automation == "human"


@dataclass(frozen=True)
class CommConfig:
    rate_hz: float = 20.0
    delay_ms: float = 0.0
    jitter_ms: float = 0.0
    loss: float = 0.0


@dataclass(frozen=True)
class MonteCarloSpec:
    p0_range: tuple[float, float] = (-290.0, -200.0)
    v0_range: tuple[float, float] = (8.0, 12.0)


@dataclass(frozen=True)
class Scenario:
    name: str
    intersection: Intersection
    vehicles: tuple[VehicleSpec, ...]
    law: Mapping[str, Any] = field(default_factory=dict)  # the law section as written (services.controller.law)
    comm: CommConfig = field(default_factory=CommConfig)
    controller_rate_hz: float = 100.0
    duration_s: float = 60.0
    r_cz: float = 300.0
    monte_carlo: MonteCarloSpec = field(default_factory=MonteCarloSpec)
    source: str = "<scenario>"

    def __reduce__(self) -> tuple[Any, tuple[Any, ...]]:
        """Picklable (for the Monte Carlo's processes): the read-only law section goes as a dict."""
        state = {f: getattr(self, f) for f in self.__dataclass_fields__}
        state["law"] = dict(self.law)
        return _rebuild_scenario, (state,)

    @property
    def names(self) -> list[str]:
        return [v.whoami for v in self.vehicles]

    @property
    def dt(self) -> float:
        return 1.0 / self.controller_rate_hz

    @classmethod
    def load(cls, path: str | FsPath) -> Scenario:
        return cls.from_dict(read_yaml(path, ScenarioError), base_dir=FsPath(path).parent, source=str(path))

    @classmethod
    def from_dict(cls, d: Any, *, base_dir: str | FsPath = ".", source: str = "<dict>") -> Scenario:
        if not isinstance(d, Mapping):
            raise ScenarioError(source, "<root>", "expected a mapping")

        def num(key: str, value: Any, lo: float | None = None, lo_open: bool = False) -> float:
            if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
                raise ScenarioError(source, key, f"expected a finite number, got {value!r}")
            if lo is not None and (value < lo or (lo_open and value == lo)):
                raise ScenarioError(source, key, f"must be {'>' if lo_open else '>='} {lo}, got {value}")
            return float(value)

        for key in ("intersection", "vehicles"):
            if key not in d:
                raise ScenarioError(source, key, "missing")
        inter_ref = d["intersection"]
        if isinstance(inter_ref, Mapping):
            inter = Intersection.from_dict(inter_ref, source=f"{source}:intersection")
        elif isinstance(inter_ref, str):
            inter = Intersection.load(FsPath(base_dir) / inter_ref)
        else:
            raise ScenarioError(source, "intersection", "expected a file name or a mapping")
        r_cz = num("cooperation_zone_radius", d.get("cooperation_zone_radius", inter.r_cz), 0.0, True)
        law_d = d.get("law", {}) or {}
        if not isinstance(law_d, Mapping):
            raise ScenarioError(source, "law", "expected a mapping")
        for key, value in law_d.items():
            if not isinstance(key, str) or not (value is None or isinstance(value, str | int | float | bool)):
                raise ScenarioError(source, f"law.{key}", f"expected a scalar, got {value!r}")
        law_cfg = MappingProxyType(dict(law_d))
        comm_d = d.get("comm", {}) or {}
        if not isinstance(comm_d, Mapping):
            raise ScenarioError(source, "comm", "expected a mapping")
        comm = CommConfig(
            rate_hz=num("comm.rate_hz", comm_d.get("rate_hz", 20.0), 0.0, True),
            delay_ms=num("comm.delay_ms", comm_d.get("delay_ms", 0.0), 0.0),
            jitter_ms=num("comm.jitter_ms", comm_d.get("jitter_ms", 0.0), 0.0),
            loss=num("comm.loss", comm_d.get("loss", 0.0), 0.0),
        )
        if comm.loss >= 1.0:
            raise ScenarioError(source, "comm.loss", "must be < 1")
        raw_v = d["vehicles"]
        if not isinstance(raw_v, list) or not raw_v:
            raise ScenarioError(source, "vehicles", "expected a non-empty list")
        vehicles = []
        for i, vd in enumerate(raw_v):
            key = f"vehicles[{i}]"
            if not isinstance(vd, Mapping):
                raise ScenarioError(source, key, "expected a mapping")
            for k in ("whoami", "path", "length", "p0", "v0"):
                if k not in vd:
                    raise ScenarioError(source, f"{key}.{k}", "missing")
            if vd["path"] not in inter.paths:
                raise ScenarioError(source, f"{key}.path", f"no path {vd['path']!r} in {inter.source}")
            automation = vd.get("automation", "autonomous")
            if automation not in ("human", "autonomous"):
                raise ScenarioError(source, f"{key}.automation", "expected 'human' or 'autonomous'")
            prof = vd.get("speed_profile", "constant")
            profile: tuple[tuple[float, float], ...] | None = None
            if prof != "constant":
                if not isinstance(prof, list) or not prof:
                    raise ScenarioError(source, f"{key}.speed_profile", "expected 'constant' or [[t, v], ...]")
                try:
                    profile = tuple((float(t), float(v)) for t, v in prof)
                except (TypeError, ValueError) as exc:
                    raise ScenarioError(source, f"{key}.speed_profile", str(exc)) from exc
            vs = VehicleSpec(
                whoami=str(vd["whoami"]),
                path=str(vd["path"]),
                length=num(f"{key}.length", vd["length"], 0.0),
                p0=num(f"{key}.p0", vd["p0"]),
                v0=num(f"{key}.v0", vd["v0"], 0.0),
                type=str(vd.get("type", "car")),
                automation=automation,
                a_max=num(f"{key}.a_max", vd.get("a_max", 2.0), 0.0, True),
                b_max=num(f"{key}.b_max", vd.get("b_max", 4.0), 0.0, True),
                tau=num(f"{key}.tau", vd.get("tau", 0.3), 0.0),
                speed_profile=profile,
            )
            if abs(vs.p0) > r_cz:
                raise ScenarioError(source, f"{key}.p0", f"start {vs.p0} m outside the cooperation zone {r_cz} m")
            vehicles.append(vs)
        if len({v.whoami for v in vehicles}) != len(vehicles):
            raise ScenarioError(source, "vehicles", "duplicate whoami")
        mc_d = d.get("monte_carlo", {}) or {}
        ranges: dict[str, tuple[float, float]] = {}
        for key, default in (("p0_range", (-290.0, -200.0)), ("v0_range", (8.0, 12.0))):
            value = mc_d.get(key, default)
            if not isinstance(value, list | tuple) or len(value) != 2:
                raise ScenarioError(source, f"monte_carlo.{key}", "expected two numbers [lo, hi]")
            ranges[key] = (num(f"monte_carlo.{key}[0]", value[0]), num(f"monte_carlo.{key}[1]", value[1]))
        mc = MonteCarloSpec(p0_range=ranges["p0_range"], v0_range=ranges["v0_range"])
        if len(mc.p0_range) != 2 or max(abs(x) for x in mc.p0_range) > r_cz:
            raise ScenarioError(source, "monte_carlo.p0_range", "two positions inside the cooperation zone")
        return cls(
            name=str(d.get("name", FsPath(source).stem)),
            intersection=inter,
            vehicles=tuple(vehicles),
            law=law_cfg,
            comm=comm,
            controller_rate_hz=num("controller_rate_hz", d.get("controller_rate_hz", 100.0), 0.0, True),
            duration_s=num("duration_s", d.get("duration_s", 60.0), 0.0, True),
            r_cz=r_cz,
            monte_carlo=mc,
            source=source,
        )


def _rebuild_scenario(state: dict[str, Any]) -> Scenario:
    return Scenario(**{**state, "law": MappingProxyType(dict(state["law"]))})
