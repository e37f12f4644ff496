"""A typed Python SDK for the fleet server over httpx (synchronous). The request and response models
are those of :mod:`vertiakd.api`, the one home of the HTTP contract.

    with FleetClient("http://127.0.0.1:8000", api_key) as fleet:
        prior = fleet.request_prior("novel.npz", config="1.2,0.7,1.1")
        bundle_dir = fleet.download_bundle(prior.library_version, "runs/bundles")

An error answer raises :class:`ApiError` (status, error code, field, detail). Failures to connect are
retried (``retries`` times, with backoff; nothing was sent, so even a POST is safe to repeat); a
connection that fails later raises ``httpx.TransportError`` and is not retried, since the server may
have acted on it.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path
from typing import Any, TypeVar

import httpx
from pydantic import BaseModel, TypeAdapter, ValidationError

from vertiakd import api, bundle_tar
from vertiakd.bundle import Bundle, BundleError
from vertiakd.config import VehicleConfig
from vertiakd.logs import Log, log_bytes

M = TypeVar("M", bound=BaseModel)
_FULL_VERSION = 64  # hex characters of a library version
_SPOOL_BYTES = 64 << 20  # a downloaded bundle stays in memory up to this size, then goes to disk


class ApiError(Exception):
    """The server answered with an error: ``status`` and the fields of ``vertiakd.api.ErrorResponse``."""

    def __init__(self, status: int, error: str, field: str | None, detail: str):
        where = f" ({field})" if field else ""
        super().__init__(f"{status} {error}{where}: {detail}")
        self.status = status
        self.error = error
        self.field = field
        self.detail = detail


class FleetClient:
    def __init__(
        self,
        base_url: str,
        api_key: str | None = None,
        *,
        timeout: float = 30.0,
        retries: int = 3,
    ):
        headers = {api.API_KEY_HEADER: api_key} if api_key else {}
        self._http = httpx.Client(
            base_url=base_url.rstrip("/"),
            headers=headers,
            timeout=timeout,
            transport=httpx.HTTPTransport(retries=retries),
        )

    def close(self) -> None:
        self._http.close()

    def __enter__(self) -> FleetClient:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    # --- plumbing -----------------------------------------------------------------------------

    def _send(self, method: str, path: str, **kwargs: Any) -> httpx.Response:
        response = self._http.request(method, path, **kwargs)
        if response.is_error:
            raise _error(response)
        return response

    def _get(self, model: type[M], path: str, **params: Any) -> M:
        query = {k: v for k, v in params.items() if v is not None}
        return model.model_validate_json(self._send("GET", path, params=query).content)

    def _list(self, model: type[M], path: str, **params: Any) -> list[M]:
        query = {k: v for k, v in params.items() if v is not None}
        return TypeAdapter(list[model]).validate_json(self._send("GET", path, params=query).content)  # type: ignore[valid-type]

    # --- probes -------------------------------------------------------------------------------

    def health(self) -> api.Health:
        return self._get(api.Health, "/healthz")

    def ready(self) -> api.Ready:
        """Readiness; a server that is not ready answers 503 with the reason, returned here, not raised."""
        response = self._http.get("/readyz")
        if response.status_code not in (200, 503):
            raise _error(response)
        return api.Ready.model_validate_json(response.content)

    # --- priors -------------------------------------------------------------------------------

    def request_prior(
        self,
        log: Log | bytes | str | os.PathLike[str],
        *,
        config: VehicleConfig | str | None = None,
        vehicle_id: str | None = None,
    ) -> api.PriorResponse:
        """``alpha_prior`` for a log (a :class:`Log`, a file's bytes or its path); ``config`` as a
        VehicleConfig or ``"mass_scale,tire_friction,spring_scale"``; without it, the registered
        vehicle's configuration if it has one, else an unconditional prior."""
        if isinstance(log, Log):
            data = log_bytes(log)
        elif isinstance(log, bytes):
            data = log
        else:
            data = Path(log).read_bytes()
        fields = {}
        if config is not None:
            fields["config"] = config.model_dump_json() if isinstance(config, VehicleConfig) else config
        if vehicle_id is not None:
            fields["vehicle_id"] = vehicle_id
        response = self._send(
            "POST", f"{api.API_PREFIX}/priors", files={"log": ("log.npz", data)}, data=fields
        )
        return api.PriorResponse.model_validate_json(response.content)

    def get_prior(self, request_id: str) -> api.Prior:
        return self._get(api.Prior, f"{api.API_PREFIX}/priors/{request_id}")

    def list_priors(
        self, *, vehicle_id: str | None = None, limit: int = 100, offset: int = 0
    ) -> list[api.Prior]:
        return self._list(
            api.Prior, f"{api.API_PREFIX}/priors", vehicle_id=vehicle_id, limit=limit, offset=offset
        )

    # --- vehicles -----------------------------------------------------------------------------

    def create_vehicle(
        self, vehicle_id: str, name: str, configuration: VehicleConfig | None = None
    ) -> api.Vehicle:
        body = api.VehicleCreate(id=vehicle_id, name=name, configuration=configuration)
        response = self._send("POST", f"{api.API_PREFIX}/vehicles", json=body.model_dump(mode="json"))
        return api.Vehicle.model_validate_json(response.content)

    def list_vehicles(self, *, limit: int = 100, offset: int = 0) -> list[api.Vehicle]:
        return self._list(api.Vehicle, f"{api.API_PREFIX}/vehicles", limit=limit, offset=offset)

    def get_vehicle(self, vehicle_id: str) -> api.VehicleDetail:
        return self._get(api.VehicleDetail, f"{api.API_PREFIX}/vehicles/{vehicle_id}")

    # --- libraries ----------------------------------------------------------------------------

    def publish(self, bundle_dir: str | os.PathLike[str], *, activate: bool = False) -> api.Published:
        """Publish the bundle at ``bundle_dir`` (verified here first, then by the server)."""
        archive = bundle_tar.pack_dir(bundle_dir)
        response = self._send(
            "POST",
            f"{api.API_PREFIX}/libraries",
            files={"bundle": ("bundle.tar", archive, "application/x-tar")},
            data={"activate": "true" if activate else "false"},
        )
        return api.Published.model_validate_json(response.content)

    def list_libraries(self, *, limit: int = 100, offset: int = 0) -> list[api.Library]:
        return self._list(api.Library, f"{api.API_PREFIX}/libraries", limit=limit, offset=offset)

    def get_library(self, version: str) -> api.Library:
        return self._get(api.Library, f"{api.API_PREFIX}/libraries/{version}")

    def active_library(self) -> api.Library:
        return self._get(api.Library, f"{api.API_PREFIX}/libraries/active")

    def set_active(self, version: str) -> api.Activation:
        body = api.ActivateRequest(version=version).model_dump()
        response = self._send("PUT", f"{api.API_PREFIX}/libraries/active", json=body)
        return api.Activation.model_validate_json(response.content)

    def rollback(self) -> api.Activation:
        response = self._send("POST", f"{api.API_PREFIX}/libraries/active/rollback")
        return api.Activation.model_validate_json(response.content)

    def descriptors(self, version: str | None = None) -> api.Descriptors:
        return self._get(api.Descriptors, f"{api.API_PREFIX}/descriptors", version=version)

    def download_bundle(self, version: str, dest: str | os.PathLike[str]) -> Path:
        """The bundle of ``version`` (or a unique prefix) as ``dest/<full version>``, verified with
        :meth:`Bundle.open`; a copy already there that verifies is used without downloading again."""
        full = version if len(version) == _FULL_VERSION else self.get_library(version).version
        target = Path(dest) / full
        if _cached(target, full):
            return target
        shutil.rmtree(target, ignore_errors=True)  # a damaged copy is replaced
        with (
            self._http.stream("GET", f"{api.API_PREFIX}/libraries/{full}/bundle") as response,
            tempfile.SpooledTemporaryFile(max_size=_SPOOL_BYTES) as archive,
        ):
            if response.is_error:
                response.read()
                raise _error(response)
            for chunk in response.iter_bytes():
                archive.write(chunk)
            archive.seek(0)
            try:
                bundle = bundle_tar.unpack(archive, target)
            except (BundleError, OSError):
                if _cached(target, full):  # another process unpacked the same version meanwhile
                    return target
                raise
        if bundle.version != full:
            shutil.rmtree(target)
            raise BundleError(f"the server sent bundle {bundle.version} for version {full}")
        return target


def _cached(target: Path, version: str) -> bool:
    if not target.is_dir():
        return False
    try:
        return Bundle.open(target).version == version
    except BundleError:
        return False


def _error(response: httpx.Response) -> ApiError:
    try:
        body = api.ErrorResponse.model_validate_json(response.content)
    except ValidationError:  # not the server's JSON (a proxy, say): keep what it said
        return ApiError(
            response.status_code, "http_error", None, response.text[:500] or response.reason_phrase
        )
    return ApiError(response.status_code, body.error, body.field, body.detail)
