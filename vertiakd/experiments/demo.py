"""The main job end to end on embedded defaults: SQLite registry, loopback, the quick preset.

1. load the quick fleet bundle (the committed one, or train it when missing),
2. start the fleet server (``vertiakd serve``) on a fresh SQLite registry, with an admin key,
3. publish the bundle and activate it,
4. drive a novel vehicle (never in the training fleet) for one minute of sinusoidal exploration in
   the simulator,
5. request its prior over HTTP, with and without its configuration, and print descriptors, SWD,
   weights and alpha_prior.

Every process it starts is stopped at the end, also on Ctrl-C.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from rich.console import Console
from rich.table import Table

from client.sdk import FleetClient
from fleet_registry import open_registry
from sim.collect import CollectJob, record
from sim.env import VehicleSim
from sim.terrain import WorldSpec, generate
from vertiakd.api import PriorResponse
from vertiakd.bundle import Bundle
from vertiakd.config import VehicleConfig, preset
from vertiakd.experiments.processes import free_port
from vertiakd.logs import Log, write_log

COMMITTED_BUNDLE = Path(__file__).resolve().parents[2] / "bundles" / "quick"
SERVER_START_TIMEOUT_S = 60.0


@contextmanager
def fleet_server(registry_dir: Path, console: Console) -> Iterator[tuple[str, str]]:
    """A fleet server on a fresh SQLite registry in ``registry_dir``: yields (url, admin key)."""
    shutil.rmtree(registry_dir, ignore_errors=True)
    registry_dir.mkdir(parents=True)
    url = f"sqlite:///{registry_dir / 'registry.db'}"
    artifacts = registry_dir / "artifacts"
    registry = open_registry(url, artifacts)
    _, key = registry.create_api_key("demo-admin", ["admin", "vehicle"])
    registry.close()
    port = free_port()
    env = {**os.environ, "VERTIAKD_REGISTRY_URL": url, "VERTIAKD_ARTIFACT_DIR": str(artifacts)}
    cmd = [sys.executable, "-m", "vertiakd.cli", "serve", "--port", str(port), "--log-level", "warning"]
    proc = subprocess.Popen(cmd, env=env)
    base = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + SERVER_START_TIMEOUT_S
        with FleetClient(base, key, retries=0) as fleet:
            while True:
                if proc.poll() is not None:
                    raise RuntimeError(f"the fleet server exited with status {proc.returncode}")
                try:
                    fleet.health()
                    break
                except Exception:  # not listening yet
                    if time.monotonic() > deadline:
                        raise RuntimeError("the fleet server did not answer /healthz in time") from None
                    time.sleep(0.2)
        console.print(f"fleet server up at {base} (registry {url})")
        yield base, key
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        console.print("fleet server stopped")


def ensure_bundle(bundle: Path | None, console: Console) -> Path:
    """The given bundle, else the committed quick bundle, else a freshly trained quick bundle."""
    if bundle is not None:
        return bundle
    if (COMMITTED_BUNDLE / "manifest.json").is_file():
        return COMMITTED_BUNDLE
    console.print("no committed bundle found: training the quick preset (about 15-20 minutes)")
    from sim.collect import collect, sample_fleet
    from vertiakd.pipeline import train

    cfg = preset("quick")
    data = Path("runs/quick/data")
    if not (data / "dataset.json").is_file():
        fleet = [(f"train-{i}", c) for i, c in enumerate(sample_fleet(cfg.collect.fleet_size, cfg.seed))]
        collect(fleet, [WorldSpec.parse(w) for w in cfg.collect.worlds], data, seed=cfg.seed)
    return train(data, "runs/quick", cfg, console=console).bundle


def novel_log(vehicle: VehicleConfig, world: str, minutes: float, seed: int) -> Log:
    """One-minute (by default) exploration log of a new vehicle, as it would drive on arrival."""
    cfg = preset("quick")
    spec = WorldSpec.parse(world)
    sim = VehicleSim(vehicle, generate(spec), cfg.patch)
    job = CollectJob(vehicle, "novel", spec, minutes, seed, cfg.collect.episode_seconds)
    return record(sim, job, cfg.patch)


def prior_table(title: str, prior: PriorResponse) -> Table:
    table = Table(title=title)
    for col in ("descriptor", "SWD", "weight", "retained"):
        table.add_column(col, justify="right")
    for d in prior.descriptors:
        table.add_row(str(d.descriptor), f"{d.swd:.4f}", f"{d.weight:.3f}", "yes" if d.retained else "")
    return table


def run_demo(
    out: Path, vehicle: VehicleConfig, world: str, bundle: Path | None, minutes: float, console: Console
) -> dict[str, object]:
    out.mkdir(parents=True, exist_ok=True)
    console.rule("1. the fleet library")
    bundle_dir = ensure_bundle(bundle, console)
    b = Bundle.open(bundle_dir)
    prov = b.manifest.provenance
    console.print(
        f"bundle {b.version[:12]} ({b.manifest.preset} preset, commit {str(prov.get('commit'))[:10]}, "
        f"seed {prov.get('seed')}); training fleet {prov.get('vehicles')}"
    )
    with fleet_server(out / "registry", console) as (url, key), FleetClient(url, key) as fleet:
        console.rule("2. publish the library")
        published = fleet.publish(bundle_dir, activate=True)
        console.print(f"published {published.library.version[:12]}, active")
        console.rule(f"3. a new vehicle {vehicle.label()} drives {minutes:g} min on {world}")
        start = time.perf_counter()
        log = novel_log(vehicle, world, minutes, seed=7)
        log_path = write_log(out / "novel_vehicle.npz", log)
        console.print(f"{len(log)} transitions in {time.perf_counter() - start:.1f} s -> {log_path}")
        console.rule("4. alpha_prior from the fleet server")
        fleet.create_vehicle("demo-novel", name="novel vehicle", configuration=vehicle)
        results: dict[str, object] = {}
        for label, config in (("with its configuration", vehicle), ("without configuration", None)):
            prior = fleet.request_prior(log_path, config=config, vehicle_id="demo-novel" if config else None)
            console.print(prior_table(f"prior {label} (conditional={prior.conditional})", prior))
            console.print(
                f"alpha_prior = [{', '.join(f'{a:.3f}' for a in prior.alpha_prior)}]; "
                f"OOD score {prior.ood_score:.2f} (>1 is out of distribution); windows {prior.windows}"
            )
            for w in prior.warnings:
                console.print(f"[yellow]warning: {w}[/yellow]")
            results[label] = prior.model_dump(mode="json")
        console.print(f"vehicles in the registry: {[v.id for v in fleet.list_vehicles()]}")
    return results
