"""The main job end to end on embedded defaults: SQLite registry, Zenoh on loopback, the quick library.

1. open the fleet bundle (the committed quick bundle unless another is given);
2. start the fleet server (``vertiakd serve``) on a fresh SQLite registry, create an admin and a
   vehicle API key, publish the bundle and activate it;
3. start a simulated vehicle that is not in the training fleet (``vertiakd sim``) on a free loopback
   port, multicast scouting off;
4. run the vehicle client in this process, the very :func:`client.vehicle_client.drive` that
   ``vertiakd drive`` runs: it finds the vehicle over Zenoh, explores for a minute, POSTs that log for
   ``alpha_prior``, downloads the bundle into its cache (by version, the content hash), then follows a
   reference path with MPPI at 10 Hz while RLS refines alpha;
5. print the prior and the navigation metrics, plot the executed path against the reference and write
   a JSON summary.

Every process it starts is stopped when it ends, also on Ctrl-C and on errors. The run folder holds
``registry/`` (database and artifacts), ``server.log``, ``vehicle.log``, ``cache/`` (the client's
bundles and priors), ``client/`` (what ``vertiakd drive`` writes: ``explore.npz``, ``run.npz``,
``summary.json``), ``path.png`` and ``summary.json`` (the demo's, with the client's inside).
"""

from __future__ import annotations

import json
import math
import shutil
import time
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.table import Table

from client.costs import ReferencePath
from client.mppi import MPPIConfig
from client.prior import PriorCache
from client.sdk import ApiError, FleetClient
from client.vehicle_client import NavigationConfig, drive
from fleet_registry import open_registry
from sim.terrain import WorldSpec
from vertiakd.api import PriorResponse
from vertiakd.bundle import Bundle, BundleError
from vertiakd.config import VehicleConfig
from vertiakd.experiments.path_plot import plot_executed_paths
from vertiakd.experiments.processes import VERTIAKD, child_process, free_port, vehicle_process, wait_listening
from vertiakd.logs import read_log

COMMITTED_BUNDLE = Path(__file__).resolve().parents[2] / "bundles" / "quick"
SERVER_START_TIMEOUT_S = 60.0
VEHICLE_ID = "demo-novel"
TRAIN_HINT = (
    "build one with `vertiakd train --preset quick --data runs/quick/data --out runs/quick` and give "
    "`--bundle runs/quick/bundle`"
)


@dataclass(frozen=True)
class DemoSettings:
    """One demo run; each field is an option of ``vertiakd demo``, which holds the defaults."""

    out: Path  # run folder
    bundle: Path  # fleet bundle directory
    vehicle: str  # mass_scale,tire_friction,spring_scale of the new vehicle
    world: str  # SEED:DIFFICULTY it drives in
    path: str  # a named path (client.costs.NAMED_PATHS) or a .csv / .json waypoint file
    path_length_m: float  # m, length of a named path
    time_limit_s: float  # s of vehicle time to reach the goal
    explore_s: float  # s of vehicle time explored for the prior
    samples: int  # MPPI K
    horizon: int  # MPPI T (steps of 0.1 s)

    def __post_init__(self) -> None:
        """Refuse bad settings before any process starts, naming the field."""
        for name in ("path_length_m", "time_limit_s", "explore_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be > 0, got {value}")
        for name, least in (("samples", 2), ("horizon", 1)):
            if getattr(self, name) < least:
                raise ValueError(f"{name} must be >= {least}, got {getattr(self, name)}")
        for name, check in (("vehicle", self.config), ("world", self.world_spec), ("path", self.reference)):
            try:
                check()
            except ValueError as exc:
                raise ValueError(f"{name}: {exc}") from None
        half = self.world_spec().size_m / 2
        if float(self.reference().waypoints.abs().max()) > half:
            raise ValueError(
                f"path: the reference path leaves world {self.world}'s map (|x|, |y| <= {half:g} m); give "
                "a shorter --path-length or other waypoints"
            )
        if not (self.bundle / "manifest.json").is_file():
            raise ValueError(f"bundle: no fleet bundle at {self.bundle} (no manifest.json); {TRAIN_HINT}")

    def config(self) -> VehicleConfig:
        return VehicleConfig.parse(self.vehicle).require_simulable()

    def world_spec(self) -> WorldSpec:
        return WorldSpec.parse(self.world)

    def reference(self) -> ReferencePath:
        return ReferencePath.load(self.path, self.path_length_m)

    def navigation(self) -> NavigationConfig:
        mppi = MPPIConfig(samples=self.samples, horizon=self.horizon)
        return NavigationConfig(mppi=mppi, time_limit_s=self.time_limit_s)


@contextmanager
def fleet_server(out: Path, console: Console) -> Iterator[tuple[str, dict[str, str]]]:
    """A fleet server on a fresh SQLite registry in ``out/registry``, its output in ``out/server.log``:
    yields its URL and an API key per role (``admin`` publishes, ``vehicle`` asks for priors)."""
    registry_dir = out / "registry"
    shutil.rmtree(registry_dir, ignore_errors=True)
    registry_dir.mkdir(parents=True)
    url = f"sqlite:///{registry_dir / 'registry.db'}"
    artifacts = registry_dir / "artifacts"
    registry = open_registry(url, artifacts)
    try:
        keys = {role: registry.create_api_key(f"demo-{role}", [role])[1] for role in ("admin", "vehicle")}
    finally:
        registry.close()
    port, log = free_port(), out / "server.log"
    command = [*VERTIAKD, "serve", "--port", str(port), "--registry-url", url]
    command += ["--artifacts", str(artifacts), "--log-level", "info"]
    with child_process(command, log) as proc:
        wait_listening(proc, port, log, SERVER_START_TIMEOUT_S)  # uvicorn listens once the app started
        base = f"http://127.0.0.1:{port}"
        console.print(f"fleet server up at {base} (pid {proc.pid}), registry {url}, log {log}")
        console.print(f"API keys created: {', '.join(keys)}")
        yield base, keys


def prior_table(title: str, prior: PriorResponse) -> Table:
    table = Table(title=title)
    for col in ("descriptor", "SWD", "weight", "retained"):
        table.add_column(col, justify="right")
    for d in prior.descriptors:
        table.add_row(str(d.descriptor), f"{d.swd:.4f}", f"{d.weight:.3f}", "yes" if d.retained else "")
    return table


def navigation_table(summary: dict[str, Any]) -> Table:
    """The client's navigation figures (:meth:`client.vehicle_client.Navigator.run`'s summary)."""
    table = Table(title="navigation", show_header=False)
    path, control = summary["path"], summary["control"]
    rows = {
        "success": f"{summary['success']} (end: {summary['end']})",
        "traversal time": f"{summary['time_s']:.1f} s of vehicle time",
        "Hausdorff distance to the reference": f"{path['hausdorff_m']:.2f} m",
        "path error mean / max": f"{path['mean_error_m']:.2f} / {path['max_error_m']:.2f} m",
        "final distance to the goal": f"{path['final_distance_to_goal_m']:.2f} m",
        **{
            f"{angle} mean / max (abs)": f"{summary[f'{angle}_deg']['mean_abs']:.1f} / "
            f"{summary[f'{angle}_deg']['max_abs']:.1f} deg"
            for angle in ("roll", "pitch")
        },
        "control steps": f"{control['steps']} (MPPI K={control['samples']}, T={control['horizon']}); "
        f"plan {_ms(control['step_ms'])}, {control['steps_over_dt']} over 0.1 s",
    }
    if (k := control.get("samples_achieved")) is not None:
        # Under the planning deadline K adapts (client.planner); a lockstep run plans with K always.
        rows["plans"] = (
            f"{control['plans']}, K achieved p50 {k['p50']:.0f} (min {k['min']}) under the "
            f"{control['plan_deadline_ms']:.0f} ms deadline; braked for want of a plan "
            f"{control['braked_steps']}"
            if control.get("plan_deadline_ms") is not None
            else f"{control['plans']} with K={control['samples']}"
        )
    rls = summary["rls"]
    # Every RLS counter, as the client reports it (updates, rejected transitions, ...).
    rows["RLS"] = ", ".join(f"{k} {v}" for k, v in rls.items() if isinstance(v, int | bool))
    errors = rls["one_step_error_m"]
    rows["RLS one-step error"] = f"first 10 s {errors['first_10s']} m, last 10 s {errors['last_10s']} m"
    for key, value in rows.items():
        table.add_row(key, value)
    return table


def _ms(percentiles: dict[str, float] | None) -> str:
    return "-" if percentiles is None else ", ".join(f"{k} {v:.0f} ms" for k, v in percentiles.items())


def _report_prior(prior: dict[str, Any], cache: PriorCache, console: Console) -> None:
    """Descriptors, SWD, weights and flags of the prior the client used (the server's full answer,
    from the client's cache, when it came from the server or that cache)."""
    console.print(f"prior from {prior['source']}: {prior['note']}")
    response = cache.load(VEHICLE_ID, prior["library_version"]) if prior["source"] != "fleet_mean" else None
    if response is None:
        console.print(f"alpha_prior (fleet mean) = {prior['alpha']}")
        return
    console.print(prior_table(f"prior of {VEHICLE_ID} (conditional={response.conditional})", response))
    console.print(
        f"alpha_prior = [{', '.join(f'{a:.3f}' for a in response.alpha_prior)}]; retained "
        f"{response.retained}; out of distribution: {response.out_of_distribution} (OOD score "
        f"{response.ood_score:.2f}, >1 is out); {response.windows} windows"
    )
    for w in response.warnings:
        console.print(f"[yellow]warning: {w}[/yellow]", highlight=False)


def run_demo(settings: DemoSettings, console: Console) -> dict[str, Any]:
    """The demo (module docstring); returns the summary it writes to ``settings.out/summary.json``."""
    out, began = settings.out, time.perf_counter()
    out.mkdir(parents=True, exist_ok=True)
    for log in ("server.log", "vehicle.log"):  # an error points at these: none from an earlier run
        (out / log).unlink(missing_ok=True)
    wall: dict[str, float] = {}  # s per stage
    lap = began

    def stage(name: str) -> None:
        nonlocal lap
        now = time.perf_counter()
        wall[name], lap = now - lap, now

    vehicle, reference = settings.config(), settings.reference()
    cache = PriorCache(out / "cache")

    console.rule("1. the fleet library")
    bundle = Bundle.open(settings.bundle)  # verifies every file's hash
    prov = bundle.manifest.provenance
    console.print(
        f"bundle {bundle.version[:12]} at {settings.bundle} ({bundle.manifest.preset} preset, commit "
        f"{str(prov.get('commit'))[:10]}, seed {prov.get('seed')}); training fleet {prov.get('vehicles')}"
    )
    stage("library_s")
    with ExitStack() as processes:  # stopped in reverse order, also on errors and Ctrl-C
        console.rule("2. the fleet server")
        url, keys = processes.enter_context(fleet_server(out, console))
        with FleetClient(url, keys["admin"]) as admin:
            try:
                published = admin.publish(settings.bundle, activate=True)
            except ApiError as exc:
                if exc.field != "bundle":
                    raise
                # e.g. a bundle trained by an older version of the models' code
                raise BundleError(f"the fleet server refused {settings.bundle}: {exc}; {TRAIN_HINT}") from exc
        console.print(f"published library {published.library.version[:12]}, active")
        stage("server_s")

        console.rule(f"3. a new vehicle {vehicle.label()} in world {settings.world}")
        proc, endpoint = processes.enter_context(
            vehicle_process(
                vehicle, settings.world, VEHICLE_ID, out / "vehicle.log", preset_name=bundle.manifest.preset
            )
        )
        console.print(f"vehicle process {VEHICLE_ID} (pid {proc.pid}) listens on {endpoint}")
        stage("vehicle_s")

        console.rule("4. the vehicle client: explore, prior, then MPPI with RLS along the path")
        summary = drive(
            url,
            VEHICLE_ID,
            reference,
            out / "client",
            cache,
            api_key=keys["vehicle"],
            endpoint=endpoint,
            config=vehicle,
            preset_name=bundle.manifest.preset,
            explore_s=settings.explore_s,
            navigation=settings.navigation(),
            console=console,
        )
        stage("client_s")
    console.print("vehicle process and fleet server stopped")

    console.rule("5. results")
    prior = summary["prior"]
    _report_prior(prior, cache, console)
    console.print(f"bundle cached by the client at {cache.bundles / prior['library_version']}")
    console.print(navigation_table(summary))
    files = {name: str(out / name) for name in ("registry", "server.log", "vehicle.log")}
    files |= {f"client {k}": v for k, v in summary["files"].items()}
    files["client summary"] = str(out / "client" / "summary.json")
    if "run" in summary["files"]:
        verdict = "reached the goal" if summary["success"] else summary["end"]
        title = f"{vehicle.label()} in {settings.world_spec().world_id}: {verdict}"
        xy = read_log(summary["files"]["run"]).pose[:, :2]
        executed = (xy, summary["success"], "tab:blue", "executed (MPPI + RLS)")
        files["plot"] = str(plot_executed_paths(reference, [executed], title, out / "path.png"))
    files["summary"] = str(out / "summary.json")
    wall["total_s"] = time.perf_counter() - began
    result: dict[str, Any] = {
        "settings": {k: str(v) if isinstance(v, Path) else v for k, v in asdict(settings).items()},
        "library_version": bundle.version,
        "vehicle_id": VEHICLE_ID,
        "wall_s": {k: round(v, 1) for k, v in wall.items()},
        "files": files,
        "client": summary,
    }
    (out / "summary.json").write_text(json.dumps(result, indent=1) + "\n")
    table = Table(title="files", show_header=False)
    for name, where in files.items():
        table.add_row(name, where)
    console.print(table)
    console.print("wall time: " + ", ".join(f"{k.removesuffix('_s')} {v:.0f} s" for k, v in wall.items()))
    return result
