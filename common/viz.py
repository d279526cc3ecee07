"""Rerun logging for every role (docs/design.md §8): entity paths, the blueprint, and cheap, rate-limited logging.

Every process of a run logs into one recording (``recording_id`` = the run name), so a viewer merges the
actors' images and the learner's curves. Sinks: a running viewer (``viz.connect``, gRPC url) or an .rrd file
per process (``viz.save``: ``run.rrd`` becomes ``run.actor-0.rrd``, ``run.learner-0.rrd``…; open them
together with ``rerun run.*.rrd``). The SDK batches and sends on its own thread, so a log call only copies the
array; images are still logged only every ``viz.every`` steps and only by the first ``viz.actors`` actors.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from common.config import VizConfig

_VIRIDIS: np.ndarray | None = None


def colormap(values: np.ndarray) -> np.ndarray:
    """Map a 2-D float array to RGB uint8 with viridis, normalised to its own min..max."""
    global _VIRIDIS
    if _VIRIDIS is None:
        from matplotlib import colormaps

        _VIRIDIS = (colormaps["viridis"](np.linspace(0.0, 1.0, 256))[:, :3] * 255).astype(np.uint8)
    v = np.asarray(values, dtype=np.float32)
    lo, hi = float(v.min()), float(v.max())
    if not hi > lo:  # constant (or NaN) map
        return np.broadcast_to(_VIRIDIS[0], v.shape + (3,)).copy()
    idx = ((v - lo) * np.float32(255.0 / (hi - lo))).astype(np.uint8)
    return _VIRIDIS.take(idx, axis=0)


def blueprint(actor_ids: list[int], level_names: list[str]):  # noqa: ANN201 - rerun.blueprint.Blueprint
    """Heightmap, Q-map, in-hand image and q2.. bar charts of the sampled actors, next to the curves."""
    import rerun.blueprint as rrb

    actor_rows = []
    for a in actor_ids:
        bars = [rrb.BarChartView(origin=f"actor/{a}/{n}", name=f"actor {a} {n}") for n in level_names[1:]]
        actor_rows.append(
            rrb.Horizontal(
                rrb.Spatial2DView(origin=f"actor/{a}/heightmap", name=f"actor {a} heightmap"),
                rrb.Spatial2DView(origin=f"actor/{a}/q1", name=f"actor {a} q1"),
                rrb.Spatial2DView(origin=f"actor/{a}/in_hand", name=f"actor {a} in-hand"),
                *bars,
            )
        )
    curves = rrb.Horizontal(
        rrb.TimeSeriesView(origin="learner/loss", name="losses"),
        rrb.TimeSeriesView(origin="learner/td_error", name="TD error"),
        rrb.TimeSeriesView(origin="eval", name="success rate"),
    )
    return rrb.Blueprint(rrb.Vertical(*actor_rows, curves), collapse_panels=True)


class Viz:
    """A role's Rerun logger; every method is a no-op when visualisation is off for this process."""

    def __init__(
        self, cfg: VizConfig, run: str, role: str, ident: int = 0, level_names: list[str] | None = None
    ) -> None:
        self.cfg = cfg
        self.role, self.ident = role, ident
        self.enabled = cfg.enabled and (role != "actor" or ident < cfg.actors)
        self.rec = None
        if not self.enabled:
            return
        import rerun as rr

        self.rr = rr
        self.rec = rr.RecordingStream("asrse3", recording_id=run)
        if cfg.connect:
            self.rec.connect_grpc(cfg.connect)
        elif cfg.save:
            p = Path(cfg.save)
            self.rec.save(str(p.with_name(f"{p.stem}.{role}-{ident}{p.suffix or '.rrd'}")))
        else:
            raise ValueError("viz.enabled needs viz.connect (a viewer url) or viz.save (an .rrd path)")
        if role == "learner":
            names = level_names or ["q1", "q2"]
            self.rec.send_blueprint(blueprint(list(range(cfg.actors)), names))

    def wants_frame(self, step: int) -> bool:
        return self.enabled and step % max(self.cfg.every, 1) == 0

    def log_actor_step(
        self,
        step: int,
        heightmap: np.ndarray,
        in_hand: np.ndarray,
        q1: np.ndarray,
        pixel: tuple[int, int],
        levels: dict[str, np.ndarray],
    ) -> None:
        """Images of one actor step: heightmap, in-hand channels, the q1 map with the chosen pixel, q2.. bars."""
        if not self.enabled:
            return
        rr, rec, base = self.rr, self.rec, f"actor/{self.ident}"
        rec.set_time("actor_step", sequence=step)
        rec.log(f"{base}/heightmap", rr.DepthImage(heightmap, meter=1.0, colormap="viridis"))
        rec.log(f"{base}/in_hand", rr.Image(colormap(np.concatenate(list(in_hand), axis=1))))
        rec.log(f"{base}/q1", rr.Image(colormap(q1)))
        # Points2D take (x, y) = (column, row): rows of the heightmap are world x.
        rec.log(f"{base}/q1/chosen", rr.Points2D([[pixel[1], pixel[0]]], radii=1.5, colors=[[255, 0, 0]]))
        for name, values in levels.items():
            rec.log(f"{base}/{name}", rr.BarChart(np.asarray(values, dtype=np.float32)))

    def log_scalars(self, timeline: str, step: int, values: dict[str, float]) -> None:
        """Curves such as ``learner/loss/td`` or ``eval/success_rate`` (keys are entity paths)."""
        if not self.enabled:
            return
        self.rec.set_time(timeline, sequence=step)
        for path, value in values.items():
            self.rec.log(path, self.rr.Scalars(float(value)))

    def close(self) -> None:
        if self.rec is not None:
            self.rec.flush()
            self.rec.disconnect()
