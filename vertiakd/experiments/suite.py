"""``vertiakd eval all``: the paper's tables in one run (:func:`run_suite`), each a part in its own folder
and skipped when a finished run of the same bundle and settings is already there.

* ``table1``: :func:`vertiakd.experiments.prediction.run_prediction` on every novel vehicle;
* ``table2``: :func:`vertiakd.experiments.few_shot.run_few_shot` on the first ``few_shot_vehicles`` of
  them, on Table I's collected data, so its windows are Table I's;
* ``table3``: :func:`vertiakd.experiments.navigation.run_navigation` on the first
  ``navigation_vehicles``, a seen and an unseen world;
* ``table4`` and ``table5``, the paper's physical experiment in simulation (issue 35): Table I's and
  Table III's runs on a second library, trained on a fleet of platforms, with a platform none of them is
  (the trailer) as the novel vehicle, its configuration absent.

``OUT/report.md`` holds the software, the seeds, each part's wall time and every part's own report (a
part an earlier run finished in ``OUT`` too, marked so); ``OUT/results.json`` the same as data, each
part's full results staying in its folder."""

from __future__ import annotations

import hashlib
import json
import platform
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass
from datetime import UTC, datetime
from importlib import metadata
from pathlib import Path
from typing import Any, TypeVar

from rich.console import Console

from vertiakd.bundle import Bundle
from vertiakd.config import VehicleConfig
from vertiakd.experiments.baselines import BASELINES
from vertiakd.experiments.common import NovelVehicle
from vertiakd.experiments.few_shot import FewShotSettings, run_few_shot
from vertiakd.experiments.few_shot.run import BaselineFactory
from vertiakd.experiments.navigation import NavigationSettings, run_navigation
from vertiakd.experiments.prediction import PredictionSettings, run_prediction

T = TypeVar("T")
PARTS = ("table1", "table2", "table3", "table4", "table5")
PLATFORM_PARTS = ("table4", "table5")  # on the platform library
# Each part's heading in the suite's report (the part's own report heading for the first three).
TITLES = {
    "table4": "Prediction on a novel platform without a configuration (paper Table IV, in simulation)",
    "table5": "Navigation on a novel platform without a configuration (paper Table V, in simulation)",
}
SOFTWARE = ("torch", "numpy", "scipy", "mujoco", "pot", "scikit-learn")


@dataclass(frozen=True)
class SuiteSettings:
    """What every part runs on."""

    novel: tuple[VehicleConfig, ...]  # Table I's vehicles; Tables II and III take the first few
    prediction: PredictionSettings  # Table I, and Table II's split and windows
    navigation: NavigationSettings
    few_shot_seeds: int = 3
    few_shot_trajectories: tuple[int, ...] = (3, 400)
    few_shot_vehicles: int = 2
    navigation_vehicles: int = 3
    # Tables IV and V's novel vehicles: platforms the platform library never saw, without a configuration.
    platform_novel: tuple[NovelVehicle, ...] = (NovelVehicle.of_platform("trailer"),)

    def __post_init__(self) -> None:
        if not self.novel:
            raise ValueError("suite settings: name at least one novel vehicle")
        if not self.platform_novel:
            raise ValueError("suite settings: name at least one novel platform for Tables IV and V")
        for name in ("few_shot_vehicles", "navigation_vehicles"):
            if not 1 <= getattr(self, name) <= len(self.novel):
                raise ValueError(
                    f"suite settings: {name} must be in [1, {len(self.novel)}] (the novel vehicles)"
                )


def software() -> dict[str, str]:
    """Versions of Python and of the packages the numbers depend on."""
    found = {"python": platform.python_version()}
    for name in SOFTWARE:
        try:
            found[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            found[name] = "absent"
    return found


def _key(bundle: Bundle, part: str, settings: SuiteSettings, baselines: Sequence[str]) -> str:
    doc = {
        "bundle": bundle.version,
        "part": part,
        "settings": asdict(settings),
        "baselines": sorted(baselines),
    }
    return hashlib.sha256(json.dumps(doc, sort_keys=True, default=str).encode()).hexdigest()[:16]


def run_suite(
    bundle_dir: str | Path,
    data_dir: str | Path,
    out_dir: str | Path,
    settings: SuiteSettings,
    parts: Sequence[str] = PARTS,
    console: Console | None = None,
    baselines: Mapping[str, BaselineFactory] = BASELINES,
    recollected_fleet: bool = False,
    platform_bundle: str | Path | None = None,
) -> dict[str, Any]:
    """Run ``parts`` in order into ``out_dir/<part>`` (a finished part of the same key is kept), then write
    ``out_dir/report.md`` and ``out_dir/results.json``. ``data_dir``: the bundle's fleet dataset (or,
    with ``recollected_fleet``, one of its recipe: :func:`vertiakd.experiments.few_shot.run_few_shot`);
    ``baselines``: Table II's, by name; ``platform_bundle``: the library trained on a fleet of platforms
    that Tables IV and V run on (needed only for them)."""
    unknown = [p for p in parts if p not in PARTS]
    if unknown or not parts:
        raise ValueError(f"unknown or no parts {unknown}; the parts are {list(PARTS)}")
    if platform_bundle is None and (asked := [p for p in parts if p in PLATFORM_PARTS]):
        raise ValueError(
            f"{', '.join(asked)} need a library trained on a fleet of platforms: vertiakd collect "
            "--platform NAME ... then vertiakd train (README, 'Tables IV and V')"
        )
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    bundle = Bundle.open(bundle_dir)
    platforms = Bundle.open(platform_bundle) if platform_bundle is not None else None
    p = settings.prediction
    runs: dict[str, Callable[[Path], dict[str, Any]]] = {
        "table1": lambda folder: run_prediction(bundle_dir, settings.novel, folder, p, None, console),
        "table2": lambda folder: run_few_shot(
            bundle_dir,
            data_dir,
            settings.novel[: settings.few_shot_vehicles],
            folder,
            FewShotSettings(
                p,
                seeds=settings.few_shot_seeds,
                trajectories=settings.few_shot_trajectories,
                baselines=tuple(baselines),
            ),
            baselines,
            None,
            console,
            out / "table1" / "novel",
            recollected_fleet,
        ),
        "table3": lambda folder: run_navigation(
            bundle_dir,
            settings.novel[: settings.navigation_vehicles],
            folder,
            settings.navigation,
            console=console,
        ),
        "table4": lambda folder: run_prediction(
            _need(platform_bundle), settings.platform_novel, folder, p, None, console
        ),
        "table5": lambda folder: run_navigation(
            _need(platform_bundle), settings.platform_novel, folder, settings.navigation, console=console
        ),
    }
    done: dict[str, dict[str, Any]] = {}
    for part in parts:
        folder = out / part
        marker = folder / "suite.json"
        library = _need(platforms) if part in PLATFORM_PARTS else bundle
        key = _key(library, part, settings, list(baselines))
        if marker.is_file() and json.loads(marker.read_text()).get("key") == key:
            done[part] = json.loads(marker.read_text())
            if console is not None:
                console.print(f"{part}: kept from an earlier run ({done[part]['wall_s']:.0f} s then)")
            continue
        if console is not None:
            console.rule(part)
        t0 = time.perf_counter()
        runs[part](folder)
        done[part] = {"key": key, "wall_s": round(time.perf_counter() - t0, 1), "finished": time.time()}
        marker.write_text(json.dumps(done[part]))
    # Parts an earlier run finished in this folder stay in the report beside this run's, marked so and
    # with when they finished (their own reports name the bundle and settings they ran on).
    earlier = {
        part: json.loads((out / part / "suite.json").read_text())
        for part in PARTS
        if part not in done and (out / part / "suite.json").is_file() and (out / part / "report.md").is_file()
    }
    shown = {part: done.get(part) or earlier[part] for part in PARTS if part in done or part in earlier}
    doc = {
        "bundle": {
            "dir": str(bundle_dir),
            "version": bundle.version,
            "preset": bundle.manifest.preset,
            "simulator": bundle.manifest.provenance.get("simulator"),
        },
        "platform_bundle": None
        if platforms is None
        else {
            "dir": str(platform_bundle),
            "version": platforms.version,
            "platforms": platforms.manifest.provenance.get("platforms", {}),
        },
        "software": software(),
        "settings": asdict(settings),
        "parts": {
            part: {
                "wall_s": d["wall_s"],
                "folder": part,
                "finished": d.get("finished"),
                "requested": part in done,
            }
            for part, d in shown.items()
        },
    }
    (out / "results.json").write_text(json.dumps(doc, indent=1, default=str))
    (out / "report.md").write_text(
        render_suite(doc, {part: (out / part / "report.md").read_text() for part in shown})
    )
    return doc


def render_suite(doc: dict[str, Any], reports: dict[str, str]) -> str:
    """The suite's report: what it ran on and how long each part took, then each part's report with its
    headings one level down."""
    b, s = doc["bundle"], doc["settings"]
    lines = [
        "# VertiAKD on our simulator: the paper's tables",
        "",
        f"Bundle `{b['version'][:12]}` ({b['preset']} preset), simulator `{b['simulator']}`, seed "
        f"{s['prediction']['seed']}. Software: "
        + ", ".join(f"{k} {v}" for k, v in doc["software"].items())
        + ".",
        "",
        "| part | folder | wall time (s) | finished (UTC) | run |",
        "|---|---|---|---|---|",
        *(
            f"| {part} | `{d['folder']}/` | {d['wall_s']:.0f} | {_when(d.get('finished'))} | "
            f"{'this one' if d.get('requested', True) else 'an earlier one'} |"
            for part, d in doc["parts"].items()
        ),
        "",
    ]
    if (pb := doc.get("platform_bundle")) is not None:
        fleet = ", ".join(f"{vid} ({name})" for vid, name in pb["platforms"].items()) or "not recorded"
        lines += [f"Tables IV and V: platform library `{pb['version'][:12]}`, trained on {fleet}.", ""]
    for part, text in reports.items():
        body = text.splitlines()
        if part in TITLES and body and body[0].startswith("# "):
            body[0] = f"# {TITLES[part]}"
        lines += [("#" + line) if line.startswith("#") else line for line in body]
        lines.append("")
    return "\n".join(lines)


def _when(finished: float | None) -> str:
    """A part's finish time (s since the epoch) as a UTC date and minute."""
    if finished is None:
        return "–"
    return datetime.fromtimestamp(finished, UTC).strftime("%Y-%m-%d %H:%M")


def _need(value: T | None) -> T:
    """``value``, which :func:`run_suite` checked is there for the parts that use it."""
    if value is None:
        raise ValueError("Tables IV and V need the platform library")
    return value
