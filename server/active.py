"""The active library's prior engine, loaded once per version and swapped atomically.

Requests read one immutable :class:`Loaded` (a single attribute read, so a request never mixes two
libraries). A switch through this process's API is served by this process from its response on; a
switch made by another worker or process is noticed within ``check_s`` seconds by the next request (the
first activation within :data:`NO_LIBRARY_CHECK_S`).
During those seconds other workers still serve the library active before the switch, never one that
was not active at some point. Concurrent switches through one process end with it serving the
registry's last word (:meth:`ActiveLibrary.install` reads it back).
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass

import torch

from fleet_registry import Registry
from fleet_registry.scratch import locked_temp_dir
from vertiakd.bundle import Bundle
from vertiakd.prior import PriorEngine

log = logging.getLogger("server")
LOAD_PREFIX = "vertiakd-library-"  # temp folders of library loads (a killed process's: removed on start)
# s between registry reads of a worker with no library: one indexed read per request at most this often,
# only until the first activation (in a 64-client load, 12 of 3012 priors answered 409 for up to check_s).
NO_LIBRARY_CHECK_S = 0.1


@dataclass(frozen=True)
class Loaded:
    version: str
    engine: PriorEngine


class ActiveLibrary:
    """The engine this process serves, on ``device`` (``VERTIAKD_DEVICE``; see :class:`PriorEngine`)."""

    def __init__(self, registry: Registry, check_s: float, device: torch.device | str = "cpu"):
        self._registry = registry
        self._check_s = check_s
        self.device = torch.device(device)
        self._lock = threading.Lock()  # one refresh at a time
        self._loaded: Loaded | None = None
        self._checked = float("-inf")
        self._loading = False  # a refresh is loading a library (seconds: the bundle, the engine)
        self.error: str | None = None  # why the active library could not be loaded, if it could not

    def load(self, version: str) -> PriorEngine:
        """An engine for a published library, from its verified files (BundleError if unusable)."""
        with locked_temp_dir(LOAD_PREFIX) as tmp:
            path = self._registry.export_bundle(version, tmp / "bundle")
            return self.engine(Bundle.open(path))

    def engine(self, bundle: Bundle) -> PriorEngine:
        """An engine for an opened bundle, on this process's device (the bundle's errors propagate)."""
        return PriorEngine.from_bundle(bundle, self.device)

    def install(self, version: str, engine: PriorEngine) -> None:
        """Serve ``engine`` for ``version``, just made active in the registry by this process, unless a
        concurrent switch has been committed since: then the next request refreshes. Read back under the
        lock, so of two switches racing through this process the one committed last is served (without
        it, the first switch's late install could serve its library until the next check)."""
        with self._lock:
            active = self._registry.active_library()
            if active is None or active.version != version:
                self._checked = float("-inf")
                log.info("library %s was switched away from before it was installed", version)
                return
            self._loaded = Loaded(version, engine)
            self._checked = time.monotonic()
            self.error = None
        log.info("serving library %s", version)

    @property
    def stale(self) -> bool:
        """Whether the last check is older than ``check_s``, or than :data:`NO_LIBRARY_CHECK_S` while no
        library is loaded (:meth:`current` then reads the registry): a worker that started before the
        first activation serves that library as soon as another worker made it active."""
        if self._loaded is None and self._loading:
            return True  # wait for the first library, not answer 409 while another request loads it
        limit = self._check_s if self._loaded is not None else min(self._check_s, NO_LIBRARY_CHECK_S)
        return time.monotonic() - self._checked >= limit

    @property
    def loaded(self) -> Loaded | None:
        """The library loaded so far, without a check."""
        return self._loaded

    def current(self) -> Loaded | None:
        """The loaded library, after a refresh if it is :attr:`stale`; a request that finds another one
        refreshing serves the library loaded so far."""
        if self.stale:
            self.refresh(wait=self._loaded is None)
        return self._loaded

    def refresh(self, *, wait: bool = True) -> None:
        """Load the registry's active library if it is not the one loaded."""
        if not self._lock.acquire(blocking=wait):
            return
        try:
            self._checked = time.monotonic()
            active = self._registry.active_library()
            if active is None:
                self._loaded, self.error = None, None
            elif self._loaded is None or self._loaded.version != active.version:
                self._loading = True
                try:
                    self._loaded = Loaded(active.version, self.load(active.version))
                    self.error = None
                    log.info("serving library %s", active.version)
                except Exception as exc:
                    self._loaded = None
                    self.error = f"library {active.version} cannot serve priors: {exc}"
                    log.exception("%s", self.error)
                finally:
                    self._loading = False
        finally:
            self._lock.release()
