"""Rerun logging for every role (docs/viewer.md): entity paths, the blueprint, and cheap, sampled logging.

Every process of a run logs into one recording (``recording_id`` = the run name), so a viewer merges the
actors' images, the learner's curves and the run's success rate. All of them share the ``wall_time``
timeline (the blueprint opens on it), so images and curves show together; the learner's curves are also on
``learner_step``. Sinks: a running viewer (``viz.connect``, a gRPC url such as the one ``--viewer web``
serves) or an .rrd file per process (``viz.save``: ``run.rrd`` becomes ``run.actor-0.rrd``,
``run.learner-0.rrd``…; ``asrse3 train`` puts them in ``<run dir>/recordings/``; open them together with
``rerun <run dir>/recordings/*.rrd``). The SDK batches and sends on its own thread, so a log call only copies
arrays; only every ``viz.every``-th episode of the first ``viz.actors`` actors is logged, all its steps
(picks and places), and closing never waits more than ``CLOSE_SECONDS`` on a viewer that went away.

Entities: ``actor/<id>/heightmap``, ``actor/<id>/in_hand``, ``actor/<id>/q1`` (the chosen head's Q-map,
viridis, with a colour bar whose ends are labelled with the map's min and max, and the chosen pixel as a
labelled point), ``actor/<id>/levels`` (the q2..q5 bar charts over each level's values in degrees or cm,
the chosen bin in red, one label per chart), ``actor/<id>/episode/{success,length}``, ``learner/loss/*``,
``learner/td_error``, ``learner/probe/{heightmap,q1,levels,summary}`` (``learner.probe``: a fixed expert state
every ``viz.probe_every`` learner steps, its current q1 map and q2.. charts with the greedy choice in red and
the expert's in white), ``actors/success_rate``, ``actors/episode_length`` (from ``common.ops.metrics``), ``run/status``
(the supervisor's text: phase with its ETA, step, episodes, success, greedy evaluations, time left; it says
that the actors wait while the learner pretrains, when their panels are still empty).
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

import numpy as np

from common.actions import ActionGrid
from common.config import VizConfig

log = logging.getLogger(__name__)

CLOSE_SECONDS = 2.0
# Rows of one entity are sent together as one chunk at most this often. Rerun's default for a network sink
# is 8 ms, which makes every logged row a chunk of its own; a browser that opens late ingests about 10 ms of
# chunks per frame, and one row per chunk was more than a software-rendered viewer on a busy host could
# take in.
FLUSH_SECONDS = 5.0
BAR_WIDTH, BAR_GAP = 6, 3  # pixels of the q1 colour bar and the gap before it
CHOSEN_RGB = (230, 40, 40)
EXPERT_RGB = (255, 255, 255)  # the probe's expert action (learner/probe/*)
BAR_RGB = (90, 140, 200)
CHART_H, CHART_BAR, CHART_LABEL = 32, 6, 14  # pixels: bar height range, bar width, label strip per level
# The physical values and units of the levels after q1, in the order of ActionGrid.fields[2:].
LEVEL_AXES = {"theta": ("θ", "deg"), "z": ("z", "cm"), "phi": ("φ", "deg"), "psi": ("ψ", "deg")}

_VIRIDIS: np.ndarray | None = None


def _viridis() -> np.ndarray:
    global _VIRIDIS
    if _VIRIDIS is None:
        from matplotlib import colormaps

        _VIRIDIS = (colormaps["viridis"](np.linspace(0.0, 1.0, 256))[:, :3] * 255).astype(np.uint8)
    return _VIRIDIS


def colormap(values: np.ndarray) -> np.ndarray:
    """Map a 2-D float array to RGB uint8 with viridis, normalised to its own min..max."""
    lut = _viridis()
    v = np.asarray(values, dtype=np.float32)
    lo, hi = float(v.min()), float(v.max())
    if not hi > lo:  # constant (or NaN) map
        return np.broadcast_to(lut[0], v.shape + (3,)).copy()
    idx = ((v - lo) * np.float32(255.0 / (hi - lo))).astype(np.uint8)
    return lut.take(idx, axis=0)


def with_colour_bar(rgb: np.ndarray) -> np.ndarray:
    """``rgb`` with a vertical viridis bar on its right (top = the map's max, bottom = its min)."""
    h = rgb.shape[0]
    bar = _viridis()[np.linspace(255, 0, h).astype(np.int64)]
    out = np.zeros((h, rgb.shape[1] + BAR_GAP + BAR_WIDTH, 3), np.uint8)
    out[:, : rgb.shape[1]] = rgb
    out[:, rgb.shape[1] + BAR_GAP :] = bar[:, None, :]
    return out


def level_axes(grid: ActionGrid) -> dict[str, tuple[str, np.ndarray]]:
    """For each level after q1 (``q2``…): its axis title and bin values in display units."""
    values = {
        "theta": np.degrees(grid.thetas),
        "z": grid.zs * 100.0,
        "phi": np.degrees(grid.phis),
        "psi": np.degrees(grid.psis),
    }
    out = {}
    for i, name in enumerate(grid.fields[2:]):
        symbol, unit = LEVEL_AXES[name]
        out[f"q{i + 2}"] = (f"{symbol} ({unit})", values[name].astype(np.float32))
    return out


def level_charts(
    q_values: list[np.ndarray],
    chosen: np.ndarray,
    axes: dict[str, tuple[str, np.ndarray]],
    expert: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """The q2.. bar charts of one step as one RGB image (a row of bars per level, each scaled to the level's
    min..max, the chosen bin in red, ``expert``'s bins, where given and different, in white) and one label per
    row: level, axis and its range, chosen value (and the expert's), Q range.

    Drawn with numpy rather than as Rerun bar charts, which cost ~1 ms each to log."""
    names = list(axes)[: len(q_values)]
    n_max = max(len(axes[q][1]) for q in names)
    pitch = CHART_BAR + 2
    img = np.full((len(names) * (CHART_H + CHART_LABEL), n_max * pitch, 3), 24, np.uint8)
    where, labels = [], []
    rows = np.arange(CHART_H)[:, None]
    for i, q in enumerate(names):
        title, xs = axes[q]
        v = np.asarray(q_values[i], np.float32).reshape(-1)[: len(xs)]
        k = int(chosen[i])
        lo, hi = float(v.min()), float(v.max())
        h = 1 + np.round((v - lo) / (hi - lo) * (CHART_H - 1)) if hi > lo else np.full(len(v), CHART_H // 2)
        mask = np.repeat(rows >= CHART_H - h[None, :], pitch, axis=1)
        mask[:, (np.arange(mask.shape[1]) % pitch) >= CHART_BAR] = False
        bins = np.arange(mask.shape[1]) // pitch
        e = k if expert is None else int(expert[i])
        colour = np.where((bins == e)[:, None], EXPERT_RGB, BAR_RGB)
        colour = np.where((bins == k)[:, None], CHOSEN_RGB, colour)
        top = i * (CHART_H + CHART_LABEL) + CHART_LABEL
        block = img[top : top + CHART_H, : mask.shape[1]]
        block[mask] = np.broadcast_to(colour, block.shape)[mask]
        where.append([img.shape[1] / 2, top - CHART_LABEL / 2])
        theirs = "" if expert is None else f"; expert {xs[e]:.4g} (Q {v[e]:.3g})"
        labels.append(
            f"{q}: Q over {title} {xs[0]:.4g}..{xs[-1]:.4g}; chosen {xs[k]:.4g} (Q {v[k]:.3g}){theirs}; "
            f"Q {lo:.3g}..{hi:.3g}"
        )
    return img, np.asarray(where, np.float32), labels


def blueprint(actor_ids: list[int], grid: ActionGrid):  # noqa: ANN201 - rerun.blueprint.Blueprint
    """The learner's probe, then heightmap, Q-map, in-hand image and q2.. bar charts of the sampled actors,
    above the run's status and curves."""
    import rerun.blueprint as rrb

    levels = "q2" if len(grid.fields) == 3 else "q2..q5"
    probe = "learner/probe"
    actor_rows = [
        rrb.Horizontal(
            rrb.Spatial2DView(origin=f"{probe}/heightmap", name="probe: a fixed expert state (m)"),
            rrb.Spatial2DView(origin=f"{probe}/q1", name="probe q1 now (greedy red, expert white)"),
            rrb.Spatial2DView(origin=f"{probe}/levels", name=f"probe {levels} (greedy red, expert white)"),
            rrb.TextDocumentView(origin=f"{probe}/summary", name="probe: learner vs expert"),
        )
    ]
    for a in actor_ids:
        actor_rows.append(
            rrb.Horizontal(
                rrb.Spatial2DView(origin=f"actor/{a}/heightmap", name=f"actor {a} heightmap (m)"),
                rrb.Spatial2DView(origin=f"actor/{a}/q1", name=f"actor {a} q1 (colour bar: min..max)"),
                rrb.Spatial2DView(origin=f"actor/{a}/in_hand", name=f"actor {a} in-hand"),
                rrb.Spatial2DView(origin=f"actor/{a}/levels", name=f"actor {a} {levels} (chosen in red)"),
            )
        )
    unit = rrb.ScalarAxis(range=(0.0, 1.0))
    curves = rrb.Horizontal(
        rrb.TextDocumentView(origin="run/status", name="run status"),
        rrb.TimeSeriesView(origin="actors/success_rate", name="success rate (moving average)", axis_y=unit),
        rrb.TimeSeriesView(origin="actors/episode_length", name="episode length"),
        rrb.TimeSeriesView(origin="learner/loss", name="losses"),
        rrb.TimeSeriesView(origin="learner/td_error", name="TD error"),
    )
    return rrb.Blueprint(
        rrb.Vertical(*actor_rows, curves),
        rrb.TimePanel(
            timeline="wall_time", play_state="following"
        ),  # at the live edge, also when opened late
        collapse_panels=True,
    )


def recording_path(save: str, role: str, ident: int | str) -> Path:
    """The .rrd file of one process: ``run.rrd`` -> ``run.<role>-<ident>.rrd``."""
    p = Path(save)
    return p.with_name(f"{p.stem}.{role}-{ident}{p.suffix or '.rrd'}")


class Viz:
    """A role's Rerun logger; every method is a no-op when visualisation is off for this process."""

    def __init__(
        self,
        cfg: VizConfig,
        run: str,
        role: str,
        ident: int = 0,
        grid: ActionGrid | None = None,
    ) -> None:
        self.cfg = cfg
        self.role, self.ident = role, ident
        self.grid = grid or ActionGrid()
        self.enabled = cfg.enabled and (role != "actor" or ident < cfg.actors)
        self.rec = None
        if not self.enabled:
            return
        import rerun as rr

        self.rr = rr
        self.axes = level_axes(self.grid)
        _viridis()  # its matplotlib import now, not in the first logged step
        batching = rr.ChunkBatcherConfig(flush_tick=FLUSH_SECONDS)
        self.rec = rr.RecordingStream("asrse3", recording_id=run, batcher_config=batching)
        if cfg.connect:
            self.rec.connect_grpc(cfg.connect)
        elif cfg.save:
            path = recording_path(cfg.save, role, ident)
            path.parent.mkdir(parents=True, exist_ok=True)
            self.rec.save(str(path))
        else:
            raise ValueError("viz.enabled needs viz.connect (a viewer url) or viz.save (an .rrd path)")
        if role == "learner":
            self.rec.send_blueprint(blueprint(list(range(cfg.actors)), self.grid))

    def _now(self, learner_step: int | None = None) -> None:
        self.rec.set_time("wall_time", timestamp=time.time())
        if learner_step is not None:
            self.rec.set_time("learner_step", sequence=int(learner_step))

    def wants_episode(self, episode: int) -> bool:
        """Whether this actor logs the steps of ``episode`` (every ``viz.every``-th one, all its steps)."""
        return self.enabled and episode % max(self.cfg.every, 1) == 0

    def log_step(
        self,
        heightmap: np.ndarray,
        in_hand: np.ndarray,
        q_values: list[np.ndarray],
        action: np.ndarray,
    ) -> None:
        """One actor step: heightmap, in-hand channels, q1 with its colour bar and chosen pixel, q2.. bars.

        ``q_values`` are one sample's maps (q1: (S, S), or (R, S, S) for the FCN, whose chosen θ slice is
        shown), ``action`` its grid indices (px, py, θ[, z, φ, ψ])."""
        if not self.enabled:
            return
        base = f"actor/{self.ident}"
        self._now()
        self.rec.log(f"{base}/heightmap", self.rr.DepthImage(heightmap, meter=1.0, colormap="viridis"))
        self.rec.log(f"{base}/in_hand", self.rr.Image(colormap(np.concatenate(list(in_hand), axis=1))))
        self._maps(base, q_values, action)

    def log_probe(
        self,
        heightmap: np.ndarray,
        q_values: list[np.ndarray],
        action: np.ndarray,
        expert: np.ndarray,
        learner_step: int,
    ) -> None:
        """The learner's probe (``learner.probe``): a fixed expert state, the current greedy chain's q1 (its
        pixel in red, the expert's in white) and q2.. charts (the expert's bins in white), and a summary line
        of where greedy and expert agree, under ``learner/probe/``, at ``learner_step``."""
        if not self.enabled:
            return
        base = "learner/probe"
        self._now(learner_step)
        self.rec.log(f"{base}/heightmap", self.rr.DepthImage(heightmap, meter=1.0, colormap="viridis"))
        self._maps(base, q_values, action, expert)
        names = ["pixel"] + list(self.grid.fields[2:])
        same = [bool(np.array_equal(action[:2], expert[:2]))]
        same += [int(a) == int(e) for a, e in zip(action[2:], expert[2:], strict=True)]
        dist = float(np.hypot(*(np.asarray(action[:2], float) - np.asarray(expert[:2], float))))
        text = (
            f"**learner step {learner_step}**: greedy "
            + ", ".join(f"{n} {'=' if ok else '≠'} expert" for n, ok in zip(names, same, strict=True))
            + f"; greedy pixel {dist:.1f} px from the expert's"
        )
        self.rec.log(f"{base}/summary", self.rr.TextDocument(text, media_type=self.rr.MediaType.MARKDOWN))

    def _maps(
        self, base: str, q_values: list[np.ndarray], action: np.ndarray, expert: np.ndarray | None = None
    ) -> None:
        """q1 with its colour bar and labelled pixels (the chosen one; ``expert``'s) and the q2.. charts."""
        rr, rec = self.rr, self.rec
        px, py = int(action[0]), int(action[1])
        q1 = np.asarray(q_values[0], np.float32)
        if q1.ndim == 3:
            q1 = q1[int(action[2])]
        rec.log(f"{base}/q1", rr.Image(with_colour_bar(colormap(q1))))
        lo, hi = float(q1.min()), float(q1.max())
        bar_x = q1.shape[1] + BAR_GAP + BAR_WIDTH / 2
        # Points2D take (x, y) = (column, row): rows of the heightmap are world x.
        points = [[py, px], [bar_x, 0.0], [bar_x, q1.shape[0] - 1.0]]
        radii, colours = [1.5, 0.1, 0.1], [CHOSEN_RGB, [255, 255, 255], [255, 255, 255]]
        labels = [f"chosen {q1[px, py]:.3g}", f"max {hi:.3g}", f"min {lo:.3g}"]
        if expert is not None:
            ex, ey = int(expert[0]), int(expert[1])
            points.append([ey, ex])
            radii.append(1.5)
            colours.append(EXPERT_RGB)
            labels.append(f"expert {q1[ex, ey]:.3g}")
        rec.log(
            f"{base}/q1/labels",
            rr.Points2D(points, radii=radii, colors=colours, labels=labels, show_labels=True),
        )
        if len(q_values) > 1:
            marked = None if expert is None else expert[2:]
            rgb, where, texts = level_charts(q_values[1:], action[2:], self.axes, marked)
            rec.log(f"{base}/levels", rr.Image(rgb))
            rec.log(f"{base}/levels/labels", rr.Points2D(where, radii=0.1, labels=texts, show_labels=True))

    def log_episode(self, success: bool, length: int) -> None:
        """The outcome of one of this actor's episodes (every episode, not only the sampled ones)."""
        if not self.enabled:
            return
        self._now()
        self.rec.log(f"actor/{self.ident}/episode/success", self.rr.Scalars(float(bool(success))))
        self.rec.log(f"actor/{self.ident}/episode/length", self.rr.Scalars(float(length)))

    def log_curves(self, values: dict[str, float], learner_step: int | None = None) -> None:
        """Curves such as ``learner/loss/td`` or ``actors/success_rate`` (keys are entity paths), at the
        current wall time and, when given, at ``learner_step``."""
        if not self.enabled:
            return
        self._now(learner_step)
        for path, value in values.items():
            self.rec.log(path, self.rr.Scalars(float(value)))

    def log_status(self, text: str) -> None:
        """The run's status text (``run/status``, markdown), at the current wall time."""
        if not self.enabled:
            return
        self._now()
        self.rec.log("run/status", self.rr.TextDocument(text, media_type=self.rr.MediaType.MARKDOWN))

    def close(self) -> None:
        """Flush what is queued, waiting at most ``CLOSE_SECONDS``. A viewer that is gone costs no more here;
        the SDK's exit hook then gives its sink one last ~5 s try, which is why ``asrse3 train`` points the
        roles at a server inside the supervisor, alive until every role has stopped."""
        if self.rec is None:
            return
        rec, self.rec = self.rec, None
        try:
            rec.flush(timeout_sec=CLOSE_SECONDS)
        except Exception as exc:  # the SDK raises on timeout; disconnecting would wait again
            log.warning("rerun: %s; closing without waiting for the viewer", exc)
            return
        rec.disconnect()
