"""The fleet server's settings: one pydantic-settings class. Every field reads ``VERTIAKD_<NAME>`` (e.g.
``VERTIAKD_REGISTRY_URL``, ``VERTIAKD_MAX_UPLOAD_BYTES``) and a ``.env`` file in the working directory;
the registry location shares its names and defaults with ``vertiakd keys`` (``fleet_registry.defaults``).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Literal

import torch
from pydantic import Field, field_validator, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from fleet_registry.defaults import DEFAULT_ARTIFACT_DIR, DEFAULT_REGISTRY_URL
from vertiakd.devices import resolve_device

MiB = 1 << 20


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="VERTIAKD_", env_file=".env", extra="ignore")

    registry_url: str = DEFAULT_REGISTRY_URL
    artifact_dir: Path = Path(DEFAULT_ARTIFACT_DIR)

    host: str = "127.0.0.1"
    port: int = Field(default=8000, ge=0, le=65535)
    workers: int = Field(default=1, ge=1)
    log_level: Literal["critical", "error", "warning", "info", "debug"] = "info"
    # How priors share the cores: at most prior_slots read their log and compute at once (further
    # requests wait for a slot), each on torch_threads threads. Slots x threads should not exceed the
    # cores: with two 2-thread priors at once on 2 cores, OpenMP's waiting threads made each about 5x
    # slower. By default a lone request gets up to 4 cores (on 2 cores: POST /v1/priors p50 50 -> 42 ms,
    # bench.server) and the cores are shared out in slots of that size.
    torch_threads: int = Field(default_factory=lambda: min(os.cpu_count() or 1, 4), ge=1)
    prior_slots: int = Field(
        default_factory=lambda data: max(1, (os.cpu_count() or 1) // data["torch_threads"]),
        ge=1,
        description="default: cores // torch_threads",
    )
    # Where the priors' encoders compute (vertiakd.devices): auto, cpu, cuda or cuda:N. A GPU that is not
    # there fails the settings, not the first request.
    device: str = "cpu"
    # Keep freed memory in the heap for the next prior instead of returning it to the kernel after each
    # request (glibc only; see vertiakd.heap): POST /v1/priors p50 50.7 -> 38.9 ms, two servers side by side.
    retain_heap: bool = True

    # Bodies are counted while they stream in, whatever Content-Length says.
    max_upload_bytes: int = Field(default=64 * MiB, gt=0, description="largest log upload")
    max_bundle_bytes: int = Field(default=1024 * MiB, gt=0, description="largest bundle archive")
    max_json_bytes: int = Field(default=1 * MiB, gt=0, description="largest body of any other request")
    # An upload up to this size is parsed in memory; a larger one spills to a temporary file. Starlette's
    # default, 1 MiB, spilled every one-minute log (3 MB), and each chunk written after the spill costs
    # a hop to a worker thread: about 50 per request.
    upload_spool_bytes: int = Field(default=16 * MiB, gt=0)
    # None: the active library's window L, the fewest transitions that make one embedding window.
    min_transitions: int | None = Field(default=None, gt=0)
    max_transitions: int = Field(default=36_000, gt=0, description="one hour at 10 Hz")
    request_timeout_s: float = Field(default=30.0, gt=0, description="until the response starts")
    # How stale a worker's view of the active library may get when another worker switched it.
    active_check_s: float = Field(default=2.0, ge=0)

    allow_unauthenticated_reads: bool = False
    # A configuration outside the training ranges (CONFIG_RANGES): "warn" serves the prior (the
    # conditional embedding extrapolates) with a warning in the response; "reject" answers 422.
    out_of_range_config: Literal["warn", "reject"] = "warn"

    @field_validator("device")
    @classmethod
    def _device_exists(cls, spec: str) -> str:
        resolve_device(spec)
        return spec

    @property
    def torch_device(self) -> torch.device:
        return resolve_device(self.device)

    @model_validator(mode="after")
    def _transition_bounds(self) -> Settings:
        if self.min_transitions is not None and self.min_transitions > self.max_transitions:
            raise ValueError(
                f"min_transitions {self.min_transitions} exceeds max_transitions {self.max_transitions}"
            )
        return self
