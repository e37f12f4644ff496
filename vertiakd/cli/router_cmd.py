"""``vertiakd router``: a Zenoh router from the ``eclipse-zenoh`` package, for deployments without the
``eclipse/zenoh`` image (one machine, or a host that runs no containers)."""

from __future__ import annotations

import typer

from vertiakd.cli import app


@app.command()
def router(
    listen: list[str] = typer.Option(
        ["tcp/127.0.0.1:7447"],
        "--listen",
        help="Zenoh locator to listen on, repeatable (tcp/0.0.0.0:7447 to accept other machines)",
    ),
    multicast: bool = typer.Option(
        False, "--multicast/--no-multicast", help="multicast scouting (off: peers name the router)"
    ),
    duration: float | None = typer.Option(None, "--duration", min=0.0, help="s to run, then exit"),
) -> None:
    """Forward between the vehicles (``vertiakd sim --connect``) and their clients (``vertiakd drive
    --zenoh``) that connect to it; runs until SIGTERM or Ctrl-C."""
    import signal
    import threading

    import zenoh

    from vertiakd.wire import router_config

    try:
        conf = router_config(listen, multicast)
    except ValueError as exc:
        raise typer.BadParameter(str(exc), param_hint="--listen") from exc
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    with zenoh.open(conf) as session:
        typer.echo(f"zenoh router {session.zid()} listening on {', '.join(listen)}", err=True)
        stop.wait(duration)
