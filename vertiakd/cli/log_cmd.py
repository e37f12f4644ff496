"""``vertiakd log export`` (a log as MCAP for Foxglove) and ``vertiakd log import`` (a robot's ROS bag
or MCAP file as a log)."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from vertiakd.cli import log_app


@log_app.command("export")
def log_export(
    file: Path = typer.Argument(..., help="a log (.npz): collected, explored or a drive's run.npz"),
    mcap: Path = typer.Option(..., "--mcap", help="the MCAP file to write"),
    plan: Path | None = typer.Option(
        None,
        "--plan",
        help="a drive's plan.npz (reference path, MPPI's plans); default: plan.npz beside FILE when there",
    ),
) -> None:
    """Write a log as MCAP in Foxglove's schemas: poses, commands, state, patches as images, and for a
    drive's log its executed and reference paths and MPPI's planned rollouts (vertiakd/foxglove.py)."""
    from rich.console import Console

    from vertiakd.foxglove import PLAN_FILE, DrivePlan, PlanFormatError, export_mcap
    from vertiakd.logs import LogFormatError, read_log

    console = Console(stderr=True)
    try:
        log = read_log(file)
        beside = file.with_name(PLAN_FILE)
        plan_path = plan if plan is not None else (beside if beside.is_file() else None)
        drive = DrivePlan.load(plan_path) if plan_path is not None else None
    except (LogFormatError, PlanFormatError, OSError) as exc:
        raise typer.BadParameter(str(exc)) from exc
    if mcap.exists() and mcap.is_dir():
        raise typer.BadParameter(f"{mcap} is a directory", param_hint="--mcap")
    exported = export_mcap(log, mcap, drive)
    extra = f" with the drive plan {plan_path}" if plan_path is not None else ""
    console.print(
        f"wrote {exported.path}: {sum(exported.messages.values())} messages over "
        f"{exported.duration_s:.1f} s{extra}"
    )
    print(
        json.dumps(
            {"file": str(exported.path), "messages": exported.messages, "duration_s": exported.duration_s}
        )
    )


@log_app.command("import")
def log_import(
    recording: Path = typer.Argument(..., help="a ROS 1 .bag, a ROS 2 bag folder or an .mcap file"),
    config: str = typer.Option(..., "--config", help="the robot's mass_scale,tire_friction,spring_scale"),
    out: Path = typer.Option(..., "--out", help="the log file to write (.npz)"),
    odometry_topic: str = typer.Option(
        "/odom", help="nav_msgs/Odometry, PoseStamped or PoseWithCovarianceStamped"
    ),
    command_topic: str = typer.Option("/cmd_vel", help="Twist, TwistStamped or AckermannDrive(Stamped)"),
    map_topic: str = typer.Option("/elevation_map", help="grid_map_msgs/GridMap"),
    elevation_layer: str = typer.Option("elevation", help="the map's elevation layer (m)"),
    rgb_layers: str = typer.Option("color", help="one packed-RGB layer, or r,g,b layers in 0..255"),
    max_speed: float = typer.Option(5.0, help="m/s at speed = 1 (the simulator's MAX_SPEED_MPS)"),
    max_steer: float = typer.Option(0.45, help="rad of front wheel angle at steer = 1"),
    wheelbase: float = typer.Option(0.33, help="m, turns a twist's yaw rate into a steering angle"),
    preset_name: str = typer.Option(
        "quick", "--preset", help="the library's preset: its patch size and resolution"
    ),
    world: str | None = typer.Option(None, help="world id for the log (default: the recording's name)"),
    vehicle_id: str | None = typer.Option(None, "--vehicle-id", help="the robot's id, kept in the log"),
) -> None:
    """Turn a real robot's recording into a validated 10 Hz log: the state from odometry, the commands
    normalised to [-1, 1], the patches cropped from the grid map (vertiakd/robot_logs.py)."""
    from rich.console import Console

    from vertiakd.config import VehicleConfig, preset
    from vertiakd.logs import LogFormatError, summarize, write_log
    from vertiakd.robot_logs import Drive, RobotLogError, Topics, import_bag

    console = Console(stderr=True)
    try:
        vehicle = VehicleConfig.parse(config)
        topics = Topics(
            odometry_topic, command_topic, map_topic, elevation_layer, tuple(rgb_layers.split(","))
        )
        drive = Drive(max_speed, max_steer, wheelbase)
        patch = preset(preset_name).patch
    except ValueError as exc:
        raise typer.BadParameter(str(exc)) from exc
    try:
        imported = import_bag(
            recording, vehicle, patch, topics=topics, drive=drive, world_id=world, vehicle_id=vehicle_id
        )
    except (RobotLogError, LogFormatError) as exc:
        console.print(f"error: {exc}", markup=False, soft_wrap=True)
        raise typer.Exit(1) from exc
    write_log(out, imported.log)
    summary = summarize(imported.log)
    console.print(
        f"wrote {out}: {len(imported.log)} transitions in {imported.episodes} episode(s), "
        f"{imported.log.duration:.1f} s at 10 Hz, from {imported.messages}"
    )
    print(json.dumps({"file": str(out), "types": imported.types, "messages": imported.messages, **summary}))
