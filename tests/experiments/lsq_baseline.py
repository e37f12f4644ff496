"""A least-squares Table II baseline for the runner's tests: it meets the baseline protocol and its every
number follows from linear algebra, so the runner, not a network, is what the tests see."""

import torch

from vertiakd.fe_training import TrajectorySegments
from vertiakd.function_encoder import increment_targets


class LeastSquares:
    """A linear one-step model of [x_in, u, 1] fit by ridge on the fleet, refit on the adaptation data
    with a ridge towards the fleet's weights: a baseline whose every number the test can predict."""

    name = "lsq"
    fits = 0

    def __init__(self, seed: int) -> None:
        self.seed = seed
        self.W: torch.Tensor | None = None

    @staticmethod
    def _design(seg: TrajectorySegments) -> tuple[torch.Tensor, torch.Tensor]:
        x, u = seg.x.flatten(0, 1), seg.u.flatten(0, 1)
        phi = torch.cat([x, u, torch.ones(len(x), 1)], -1).double()
        return phi, increment_targets(x, seg.x_next.flatten(0, 1)).double()

    def _solve(self, phi, y, centre, lam):
        eye = torch.eye(phi.shape[1], dtype=phi.dtype)
        return torch.linalg.solve(phi.T @ phi + lam * eye, phi.T @ y + lam * centre)

    def fit(self, tasks, terrain_fn, progress=None):
        type(self).fits += 1
        parts = [self._design(seg) for seg in tasks.values()]
        phi, y = torch.cat([p[0] for p in parts]), torch.cat([p[1] for p in parts])
        self.W = self._solve(phi, y, torch.zeros(phi.shape[1], 6, dtype=phi.dtype), 1e-3)
        return {"steps": 1, "best_step": 1, "initial_val_loss": 1.0, "best_val_loss": 0.5, "seconds": 0.0}

    def adapt(self, data, terrain_fn, progress=None):
        if self.W is None:
            raise ValueError("fit first")
        phi, y = self._design(data)
        W = self._solve(phi, y, self.W, 10.0)

        def model(x, u, elev, sem):
            return (torch.cat([x, u, torch.ones(len(x), 1)], -1).double() @ W).float()

        return model, {"steps": 1, "transitions": len(phi), "seconds": 0.0}
