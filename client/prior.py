"""The prior from the fleet server, with a cache for when the server cannot answer (:func:`acquire_prior`).

POST the exploration log for ``alpha_prior`` (registering the vehicle if the server does not know it)
and download the library bundle (cached by version). The answer is kept in a :class:`PriorCache`; when
the server cannot be reached (or fails, 5xx) the client uses the cached prior of the vehicle for that
library, or else the bundle's fleet mean, and says which (:class:`PriorChoice`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import httpx
import numpy as np
from rich.console import Console

from client.sdk import ApiError, FleetClient
from vertiakd import api
from vertiakd.bundle import Bundle
from vertiakd.config import VehicleConfig
from vertiakd.library import TrainedModels
from vertiakd.logs import Log

PriorSource = Literal["server", "cache", "fleet_mean"]


class ServerUnreachable(RuntimeError):
    """The fleet server cannot serve a prior and nothing cached can stand in."""


class PriorCache:
    """``root/bundles/<version>`` (downloaded libraries) and ``root/priors/<vehicle>/<version>.json``
    (the server's last answer for that vehicle and library)."""

    def __init__(self, root: str | Path):
        self.root = Path(root)
        self.bundles = self.root / "bundles"

    def _path(self, vehicle_id: str, version: str) -> Path:
        return self.root / "priors" / vehicle_id / f"{version}.json"

    def save(self, vehicle_id: str, response: api.PriorResponse) -> Path:
        path = self._path(vehicle_id, response.library_version)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp")
        tmp.write_text(response.model_dump_json(indent=1))
        tmp.replace(path)
        return path

    def load(self, vehicle_id: str, version: str) -> api.PriorResponse | None:
        path = self._path(vehicle_id, version)
        return api.PriorResponse.model_validate_json(path.read_text()) if path.is_file() else None

    def latest(self, vehicle_id: str) -> api.PriorResponse | None:
        """The newest cached prior of the vehicle whose library bundle is cached too."""
        found = [
            api.PriorResponse.model_validate_json(p.read_text())
            for p in sorted((self.root / "priors" / vehicle_id).glob("*.json"))
        ]
        usable = [r for r in found if (self.bundles / r.library_version).is_dir()]
        return max(usable, key=lambda r: r.created_at, default=None)


@dataclass(frozen=True)
class PriorChoice:
    """The coefficients the client starts from, and where they came from."""

    alpha: np.ndarray  # (K_b,) float64
    source: PriorSource
    bundle_dir: Path
    library_version: str
    response: api.PriorResponse | None  # the server's answer, fresh or cached (None for the fleet mean)
    note: str  # why this source, for people

    def summary(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "source": self.source,
            "library_version": self.library_version,
            "note": self.note,
            "alpha": [round(float(a), 6) for a in self.alpha],
        }
        if self.response is not None:
            r = self.response
            out.update(
                request_id=r.request_id,
                conditional=r.conditional,
                out_of_distribution=r.out_of_distribution,
                retained=r.retained,
                descriptors=[d.model_dump() for d in r.descriptors],
                warnings=r.warnings,
            )
        return out


def _request(
    fleet: FleetClient, log: Log, vehicle_id: str, config: VehicleConfig | None
) -> api.PriorResponse:
    """POST the log for the vehicle, registering it first if the server does not know it."""
    try:
        return fleet.request_prior(log, config=config, vehicle_id=vehicle_id)
    except ApiError as exc:
        if exc.status != 404 or exc.field != "vehicle_id":
            raise
    fleet.create_vehicle(vehicle_id, vehicle_id, config)
    return fleet.request_prior(log, config=config, vehicle_id=vehicle_id)


def _unavailable(exc: Exception) -> bool:
    """Whether ``exc`` means the server cannot serve now (unreachable or failing), not a refusal."""
    return isinstance(exc, httpx.TransportError) or (isinstance(exc, ApiError) and exc.status >= 500)


def acquire_prior(
    server: str,
    api_key: str | None,
    vehicle_id: str,
    get_log: Any,
    cache: PriorCache,
    *,
    config: VehicleConfig | None = None,
    bundle_dir: Path | None = None,
    console: Console | None = None,
) -> tuple[PriorChoice, Log | None]:
    """The prior for the vehicle, and the log it was computed from (None when the server was not used).

    ``get_log()`` returns the adaptation log (an exploration drive, or a given log); it is called only
    once the server answered its health probe. A refusal (4xx: bad key, invalid log) raises
    :class:`~client.sdk.ApiError`; unreachable or failing servers fall back as the module docstring says.
    """
    console = console or Console(stderr=True)
    log: Log | None = None
    try:
        with FleetClient(server, api_key, timeout=60.0) as fleet:
            fleet.health()
            log = get_log()
            response = _request(fleet, log, vehicle_id, config)
            bundle = fleet.download_bundle(response.library_version, cache.bundles)
        cache.save(vehicle_id, response)
        note = f"from the fleet server at {server} (request {response.request_id})"
        choice = PriorChoice(
            np.asarray(response.alpha_prior), "server", bundle, response.library_version, response, note
        )
        return choice, log
    except (httpx.TransportError, ApiError) as exc:
        if not _unavailable(exc):
            raise
        reason = f"fleet server {server} unavailable ({type(exc).__name__}: {exc})"
    console.print(f"[yellow]{reason}[/yellow]")
    if bundle_dir is not None:
        library = Bundle.open(bundle_dir).version
        cached = cache.load(vehicle_id, library)
    else:
        cached = cache.latest(vehicle_id)
        library = cached.library_version if cached is not None else ""
        bundle_dir = cache.bundles / library if cached is not None else None
    if cached is not None and bundle_dir is not None:
        note = (
            f"{reason}; using the cached prior of request {cached.request_id} ({cached.created_at:%Y-%m-%d})"
        )
        choice = PriorChoice(np.asarray(cached.alpha_prior), "cache", bundle_dir, library, cached, note)
    elif bundle_dir is not None:
        models = TrainedModels.from_bundle(Bundle.open(bundle_dir))
        note = f"{reason}; no cached prior for {vehicle_id!r} and library {library[:12]}: the fleet mean"
        alpha = models.fleet_alpha.double().numpy()
        choice = PriorChoice(alpha, "fleet_mean", bundle_dir, library, None, note)
    else:
        raise ServerUnreachable(
            f"{reason}, and no library to fall back on: nothing cached under {cache.root} for "
            f"{vehicle_id!r}; give --bundle DIR"
        )
    console.print(f"[yellow]{choice.note}[/yellow]")
    return choice, log
