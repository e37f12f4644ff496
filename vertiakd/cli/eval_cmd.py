"""``vertiakd eval``: the paper's experiments on a trained library. Each experiment is one command of
``eval_app``; ``vertiakd eval prediction`` is Table I, ``vertiakd eval navigation`` Table III."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import typer

from vertiakd.cli import DEVICE, MPPI_WORKERS, app, device_arg, use_cores

if TYPE_CHECKING:
    from vertiakd.bundle import Bundle
    from vertiakd.experiments.common import NovelVehicle

eval_app = typer.Typer(help="Evaluate a trained library (the paper's experiments).", no_args_is_help=True)
app.add_typer(eval_app, name="eval")


def novel_vehicles(configs: list[str], platforms: list[str]) -> list[NovelVehicle]:
    """The vehicles of ``--novel``/``--vehicle`` (the fleet's four-wheeler at each configuration), then
    each ``--novel-platform`` without a configuration; at least one in all."""
    from vertiakd.config import VehicleConfig
    from vertiakd.experiments.common import NovelVehicle

    if not configs and not platforms:
        raise ValueError("name a novel vehicle: a configuration or --novel-platform")
    return [NovelVehicle(VehicleConfig.parse(v)) for v in configs] + [
        NovelVehicle.of_platform(name) for name in platforms
    ]


def _library_of(bundle: Path, preset_name: str) -> Bundle:
    """The library at ``bundle``; ValueError when it was trained with another preset than ``preset_name``."""
    from vertiakd.bundle import Bundle

    library = Bundle.open(bundle)
    if library.manifest.preset != preset_name:
        raise ValueError(f"{bundle} is a {library.manifest.preset} library, not {preset_name}")
    return library


@eval_app.command("prediction")
def prediction(
    bundle: Path = typer.Option(..., "--bundle", help="bundle directory (vertiakd train's OUT/bundle)"),
    novel: list[str] = typer.Option(
        [], "--novel", help="novel vehicle mass_scale,tire_friction,spring_scale; repeat for several"
    ),
    novel_platform: list[str] = typer.Option(
        [],
        "--novel-platform",
        help="a platform of sim.vehicle.PLATFORMS (e.g. trailer) as a novel vehicle, its configuration "
        "absent (scored without one); repeatable, after the --novel vehicles",
    ),
    world: list[str] = typer.Option(
        [],
        "--world",
        help="SEED:DIFFICULTY to collect the novel vehicles in; repeat for several "
        "(default: the bundle's training worlds plus one unseen world, the next seed at 'mid')",
    ),
    adapt_minutes: float = typer.Option(
        1.0, "--adapt-minutes", help="minutes of driving behind the second prior"
    ),
    adapt_trajectories: int = typer.Option(
        3, "--adapt-trajectories", help="trajectories of L steps behind the main prior (paper: 3)"
    ),
    minutes: float | None = typer.Option(
        None, "--minutes", help="simulated minutes per novel vehicle (default: preset collect.novel_minutes)"
    ),
    seed: int = typer.Option(0, "--seed", help="seed of collection, split and From Scratch training"),
    scratch_seeds: int = typer.Option(
        1,
        "--scratch-seeds",
        help="From Scratch bases trained per vehicle (seeds SEED, SEED+1, ...); the acceptance uses their "
        "mean. Each adds one From Scratch training (~4-8 min per vehicle on the quick preset)",
    ),
    scratch_trajectories: int | None = typer.Option(
        None,
        "--scratch-trajectories",
        min=1,
        help="From Scratch training trajectories (default: preset eval.scratch_trajectories, the paper's "
        "400); fewer trace its learning curve",
    ),
    scratch_steps: int | None = typer.Option(
        None, "--scratch-steps", min=1, help="From Scratch gradient steps (default: the fleet basis' steps)"
    ),
    workers: int = typer.Option(
        2,
        "--workers",
        help="parallel processes of the collection and of the From Scratch trainings (which share "
        "--threads between them, at least one each)",
    ),
    threads: int = typer.Option(
        1, "--threads", help="torch threads (one avoids contention on a shared 2-core machine)"
    ),
    out: Path = typer.Option(..., "--out", help="folder for report.md, results.json, PNGs and the data"),
) -> None:
    """Table I: 64-step prediction error of VertiAKD, each retained descriptor and From Scratch on novel
    vehicles, with and without their configuration (Table IV: a platform without one)."""
    from rich.console import Console

    from sim.terrain import WorldSpec
    from vertiakd.bundle import Bundle
    from vertiakd.config import preset
    from vertiakd.experiments.prediction import PredictionSettings, run_prediction

    use_cores(threads)
    console = Console()
    try:
        configs = novel_vehicles(novel, novel_platform)
        specs = [WorldSpec.parse(w) for w in world]
        # Experiment sizes come from this code's preset of the bundle's name; model sizes from the bundle.
        cfg = preset(Bundle.open(bundle).manifest.preset)
        given = {
            "minutes": minutes,
            "scratch_trajectories": scratch_trajectories,
            "scratch_steps": scratch_steps,
        }
        overrides = {k: v for k, v in given.items() if v is not None}
        settings = PredictionSettings.from_preset(
            cfg,
            adapt_minutes=adapt_minutes,
            adapt_trajectories=adapt_trajectories,
            seed=seed,
            scratch_seeds=scratch_seeds,
            workers=workers,
            **overrides,
        )
        results = run_prediction(bundle, configs, out, settings, specs or None, console)
    except ValueError as exc:
        raise typer.BadParameter(str(exc)) from exc
    for vehicle in results["vehicles"]:
        for mode, a in vehicle["acceptance"].items():
            console.print(
                f"{vehicle['label']} {mode}: VertiAKD {a['vertiakd_mse']:.4f}, best retained descriptor "
                f"{a['best_retained_mse']:.4f} ({100 * a['gain_over_best_retained']:+.1f}%), From Scratch "
                f"{a['scratch_mse']:.4f}"
            )
    console.print(f"report written to {out / 'report.md'} ({results['wall_s']['total']:.0f} s)")


@eval_app.command("navigation")
def navigation(
    bundle: Path = typer.Option(..., "--bundle", help="bundle directory (vertiakd train's OUT/bundle)"),
    vehicle: list[str] = typer.Option(
        [], "--vehicle", help="vehicle mass_scale,tire_friction,spring_scale; repeat for several"
    ),
    novel_platform: list[str] = typer.Option(
        [],
        "--novel-platform",
        help="a platform of sim.vehicle.PLATFORMS (e.g. trailer) as a vehicle, its configuration absent "
        "(the unconditional prior); repeatable, after the --vehicle ones",
    ),
    world: str | None = typer.Option(
        None, "--world", help="seen world SEED:DIFFICULTY (default: the bundle's first training world)"
    ),
    unseen_world: str | None = typer.Option(
        None,
        "--unseen-world",
        help="unseen world SEED:DIFFICULTY (default: the seed after the training worlds', at 'mid')",
    ),
    trials: int = typer.Option(5, "--trials", min=1, help="trials per vehicle, world and mode (paper: 5)"),
    path: str = typer.Option(
        "s-curve", "--path", help="reference path: straight, s-curve, loop (centred on the map), or a file"
    ),
    path_length: float = typer.Option(20.0, "--path-length", help="m, length of a named path"),
    nominal_speed: float = typer.Option(
        1.0, "--nominal-speed", help="m/s; the time limit is the path length at this speed"
    ),
    explore_s: float = typer.Option(60.0, "--explore-s", help="s of exploration for the prior in each world"),
    samples: int = typer.Option(256, "--samples", help="MPPI samples K"),
    horizon: int = typer.Option(20, "--horizon", help="MPPI horizon T (steps of 0.1 s)"),
    control_cost: float = typer.Option(
        0.0, "--control-cost", min=0.0, help="gamma of MPPI's information-theoretic control cost (0: none)"
    ),
    workers: int = MPPI_WORKERS,
    processes: int = typer.Option(
        2, "--processes", min=1, help="vehicle and world runs side by side, each in its own process"
    ),
    study: bool = typer.Option(
        True, "--study/--no-study", help="also the one-step model error with RLS on and off"
    ),
    cautious: list[float] = typer.Option(
        [],
        "--cautious",
        help="add a cautious mode (RLS on, MPPI charged W per m^2 of predicted planar variance per step); "
        "repeatable",
        metavar="W",
    ),
    seed: int = typer.Option(0, "--seed", help="seed of exploration, start poses and MPPI"),
    threads: int = typer.Option(
        1, "--threads", help="torch threads (one avoids contention on a shared 2-core machine)"
    ),
    out: Path = typer.Option(..., "--out", help="folder for report.md, results.json, PNGs and logs"),
    device: str = DEVICE,
) -> None:
    """Table III: closed-loop MPPI navigation with the adapted (RLS) and the fixed prior, in a seen and an
    unseen world, on novel vehicles run in this process."""
    from rich.console import Console

    from sim.terrain import WorldSpec
    from vertiakd.experiments.navigation import ROLES, NavigationSettings, run_navigation

    use_cores(threads)
    console = Console()

    option = "--vehicle"  # the option being parsed, named in its error
    try:
        configs = novel_vehicles(vehicle, novel_platform)
        option = "--world"
        seen = WorldSpec.parse(world) if world is not None else None
        option = "--unseen-world"
        unseen = WorldSpec.parse(unseen_world) if unseen_world is not None else None
    except ValueError as exc:
        raise typer.BadParameter(str(exc), param_hint=option) from exc
    try:
        settings = NavigationSettings(
            trials=trials,
            path=path,
            path_length_m=path_length,
            nominal_speed_mps=nominal_speed,
            explore_s=explore_s,
            samples=samples,
            horizon=horizon,
            control_cost=control_cost,
            workers=workers,
            processes=processes,
            seed=seed,
            study=study,
            cautious=tuple(cautious),
            device=str(device_arg(device)),
        )
        settings.reference()  # a bad path fails here, before any driving
        results = run_navigation(bundle, configs, out, settings, seen, unseen, console)
    except ValueError as exc:
        raise typer.BadParameter(str(exc)) from exc
    for v in results["vehicles"]:
        for role in ROLES:
            w = v["worlds"][role]
            cells = []
            for mode in results["modes"]:
                m = w["modes"][mode]["metrics"]
                hd = "–" if m["hausdorff_m"] is None else f"{m['hausdorff_m']['mean']:.2f} m"
                cells.append(f"{mode} {m['successes']}/{m['trials']} (HD {hd})")
            console.print(f"{v['label']} {role} {w['world_id']}: " + ", ".join(cells))
    console.print(f"report written to {out / 'report.md'} ({results['wall_s']['total']:.0f} s)")


@eval_app.command("baselines")
def baselines(
    bundle: Path = typer.Option(..., "--bundle", help="bundle directory (vertiakd train's OUT/bundle)"),
    data: Path = typer.Option(..., "--data", help="the fleet dataset the bundle was trained on"),
    novel: list[str] = typer.Option(
        ..., "--novel", help="novel vehicle mass_scale,tire_friction,spring_scale; repeat for several"
    ),
    world: list[str] = typer.Option(
        [], "--world", help="SEED:DIFFICULTY to collect the novel vehicles in (default: as Table I)"
    ),
    baseline: list[str] = typer.Option(
        [], "--baseline", help="maml, anycar or anycar_terrain; repeat for several (default: all)"
    ),
    seeds: int = typer.Option(3, "--seeds", min=1, help="fleet fits per baseline (seeds SEED, SEED+1, ...)"),
    trajectories: list[int] = typer.Option(
        [3, 400],
        "--trajectories",
        help="adaptation trajectories of the novel vehicle; repeat (paper: 3, 400)",
    ),
    seed: int = typer.Option(0, "--seed", help="seed of collection, split and the first fit"),
    minutes: float | None = typer.Option(
        None, "--minutes", help="simulated minutes per novel vehicle (default: preset collect.novel_minutes)"
    ),
    workers: int = typer.Option(
        2, "--workers", min=1, help="parallel processes of the collection and of the baseline fits"
    ),
    threads: int = typer.Option(1, "--threads", help="torch threads"),
    recollected_fleet: bool = typer.Option(
        False,
        "--recollected-fleet",
        help="train the baselines on a fleet dataset of the bundle's recipe whose bytes differ from the "
        "bundle's (collected on another CPU); the report says so",
    ),
    out: Path = typer.Option(..., "--out", help="folder for report.md, results.json, the PNG and the data"),
) -> None:
    """Table II: VertiAKD's three-trajectory prior against MAML, AnyCar and AnyCar-Terrain trained on the
    same fleet data and adapted with 3 and 400 trajectories, on Table I's held-out windows. An interrupted
    run resumes from its finished baselines and seeds."""
    from rich.console import Console

    from sim.terrain import WorldSpec
    from vertiakd.bundle import Bundle
    from vertiakd.config import VehicleConfig, preset
    from vertiakd.experiments.baselines import BASELINES
    from vertiakd.experiments.few_shot import FewShotSettings, run_few_shot
    from vertiakd.experiments.prediction import PredictionSettings

    use_cores(threads)
    console = Console()
    try:
        configs = [VehicleConfig.parse(v) for v in novel]
        specs = [WorldSpec.parse(w) for w in world]
        cfg = preset(Bundle.open(bundle).manifest.preset)
        overrides = {"minutes": minutes} if minutes is not None else {}
        prediction = PredictionSettings.from_preset(cfg, seed=seed, workers=workers, **overrides)
        settings = FewShotSettings(
            prediction,
            seeds=seeds,
            trajectories=tuple(trajectories),
            baselines=tuple(baseline) or tuple(BASELINES),
        )
        results = run_few_shot(
            bundle,
            data,
            configs,
            out,
            settings,
            BASELINES,
            specs or None,
            console,
            recollected_fleet=recollected_fleet,
        )
    except ValueError as exc:
        raise typer.BadParameter(str(exc)) from exc
    for vehicle in results["vehicles"]:
        cells = ", ".join(f"{r['model']} ({r['data']}) {r['mean_mse']:.4f}" for r in vehicle["rows"])
        console.print(f"{vehicle['config']}: {cells}")
    console.print(f"report written to {out / 'report.md'} ({results['wall_s']['total']:.0f} s)")


# The paper's three novel vehicles, one more inside the training ranges and one outside them in every entry.
DEFAULT_NOVEL = ["0.6,0.75,1.2", "1.6,0.8,1.6", "0.6,0.7,0.8", "1.2,0.65,1.0", "2.4,0.95,0.5"]


@eval_app.command("all")
def all_tables(
    preset_name: str = typer.Option(
        "quick", "--preset", help="the library's preset: its sizes for every part"
    ),
    bundle: Path | None = typer.Option(None, "--bundle", help="bundle directory (default: bundles/PRESET)"),
    data: Path | None = typer.Option(
        None,
        "--data",
        help="the fleet dataset the bundle was trained on, for Table II (default: runs/PRESET/data, "
        "collected if missing)",
    ),
    novel: list[str] = typer.Option(
        DEFAULT_NOVEL,
        "--novel",
        help="novel vehicles for Table I; Tables II and III take the first ones (default: the paper's three, "
        "1.2,0.65,1.0 and 2.4,0.95,0.5)",
    ),
    part: list[str] = typer.Option(
        [],
        "--part",
        help="table1 ... table5; repeat (default: all, Tables IV and V when there is a platform library)",
    ),
    platform_bundle: Path | None = typer.Option(
        None,
        "--platform-bundle",
        help="the library trained on a fleet of platforms, for Tables IV and V (default: "
        "bundles/PRESET-platforms when it exists)",
    ),
    novel_platform: list[str] = typer.Option(
        ["trailer"],
        "--novel-platform",
        help="Tables IV and V's novel vehicle, a platform of sim.vehicle.PLATFORMS; repeatable",
    ),
    seeds: int = typer.Option(3, "--seeds", min=1, help="Table II's fleet fits per baseline"),
    trials: int = typer.Option(5, "--trials", min=1, help="Table III's trials per vehicle, world and mode"),
    seed: int = typer.Option(0, "--seed", help="seed of every part"),
    workers: int = typer.Option(
        2,
        "--workers",
        min=1,
        help="parallel processes of the collections, the From Scratch trainings, Table II's baseline fits "
        "and Table III's vehicle and world runs",
    ),
    threads: int = typer.Option(1, "--threads", help="torch threads"),
    recollected_fleet: bool = typer.Option(
        False,
        "--recollected-fleet",
        help="train the baselines on a fleet dataset of the bundle's recipe whose bytes differ from the "
        "bundle's (collected on another CPU); the report says so",
    ),
    out: Path = typer.Option(..., "--out", help="folder of the parts and the combined report.md"),
) -> None:
    """Tables I to V in one run; a part finished earlier on the same bundle and settings is kept. Tables
    IV and V run on the platform library with a novel platform, its configuration absent."""
    from rich.console import Console

    from vertiakd.cli.train_cmd import ensure_fleet_data
    from vertiakd.config import VehicleConfig, preset
    from vertiakd.experiments.common import NovelVehicle
    from vertiakd.experiments.navigation import NavigationSettings
    from vertiakd.experiments.prediction import PredictionSettings
    from vertiakd.experiments.suite import PARTS, PLATFORM_PARTS, SuiteSettings, run_suite

    use_cores(threads)
    console = Console()
    bundle = bundle or Path("bundles") / preset_name
    data = data or Path("runs") / preset_name / "data"
    if platform_bundle is None and (Path("bundles") / f"{preset_name}-platforms").is_dir():
        platform_bundle = Path("bundles") / f"{preset_name}-platforms"
    parts = tuple(part) or tuple(p for p in PARTS if platform_bundle is not None or p not in PLATFORM_PARTS)
    if platform_bundle is None and not part:
        console.print("Tables IV and V skipped: no platform library (--platform-bundle)")
    try:
        library = _library_of(bundle, preset_name)
        cfg = preset(preset_name)
        if "table2" in parts:  # the baselines train on the fleet's data; no other part reads it
            ensure_fleet_data(
                cfg.model_copy(update={"seed": library.manifest.provenance.get("seed", cfg.seed)}),
                data,
                workers,
                console,
            )
        settings = SuiteSettings(
            tuple(VehicleConfig.parse(v) for v in novel),
            PredictionSettings.from_preset(cfg, seed=seed, workers=workers),
            NavigationSettings(trials=trials, seed=seed, processes=workers),
            few_shot_seeds=seeds,
            few_shot_vehicles=min(2, len(novel)),
            navigation_vehicles=min(3, len(novel)),
            platform_novel=tuple(NovelVehicle.of_platform(name) for name in novel_platform),
        )
        if platform_bundle is not None and any(p in PLATFORM_PARTS for p in parts):
            _library_of(platform_bundle, preset_name)
        doc = run_suite(
            bundle,
            data,
            out,
            settings,
            parts,
            console,
            recollected_fleet=recollected_fleet,
            platform_bundle=platform_bundle,
        )
    except ValueError as exc:
        raise typer.BadParameter(str(exc)) from exc
    times = ", ".join(f"{p} {d['wall_s']:.0f} s" for p, d in doc["parts"].items())
    console.print(f"report written to {out / 'report.md'} ({times})")
