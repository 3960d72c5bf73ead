"""Plans for the rig: `record_experiment`, one experiment of the session procedure in a run.

    RE(record_experiment(rig, trajectory="sine", duration_s=10))

The procedure (rig.procedure: approach above the surface, tare, contact search, the recorded
trajectory, retraction) runs in a thread; the recorder writes the experiment file, and the run's
documents announce it: streams `<rig>_force` and `<rig>_oct` with a StreamResource per dataset
and a StreamDatum over its rows (rig.bluesky.documents), and an `experiment` stream with the
file's path, status and counts. An experiment that does not end "complete" (a safety stop, a lost
device) still announces its file, then fails the run (`ExperimentNotComplete`): the RunEngine's
exit status is then not "success".
"""

from __future__ import annotations

import asyncio
from typing import Any

from rig.bluesky import INSTALL_HINT

try:
    import bluesky.plan_stubs as bps
    import bluesky.preprocessors as bpp
except ImportError as e:  # the extra is not installed
    raise ImportError(f"rig.bluesky needs bluesky ({e}): {INSTALL_HINT}") from e

from rig import safety
from rig.bluesky.devices import RigDevices
from rig.bluesky.documents import file_streams
from rig.plan import ExperimentPlan
from rig.procedure import ExperimentResult, describe


class ExperimentNotComplete(RuntimeError):
    """The experiment ended with another status than "complete"; names it and its file."""

    def __init__(self, result: ExperimentResult):
        self.result = result
        super().__init__(
            f"experiment {result.index}: {result.status}"
            + (f" (file {result.path})" if result.path is not None else " (no file)")
        )


def record_experiment(
    rig: RigDevices,
    trajectory: str = "sine",
    duration_s: float = 10.0,
    *,
    seed: int | None = None,
    plan: ExperimentPlan | None = None,
    md: dict[str, Any] | None = None,
):
    """One experiment (drawn as a session draws it, or `plan`), recorded, announced."""
    rt = rig.runtime
    exp = plan if plan is not None else rt.draw_plan(trajectory, duration_s, seed)
    box: dict[str, Any] = {}

    def experiment() -> asyncio.Future:
        """The procedure in its thread, started once; the RunEngine waits on a shield of it, so
        an abort or a suspension cancels the wait, never the experiment (the latch stops that)."""
        if "task" not in box:
            box["task"] = asyncio.ensure_future(asyncio.to_thread(rt.run_experiment, exp))
        return asyncio.shield(box["task"])

    def run():
        # not resumable: an experiment cannot be replayed from a checkpoint, so a suspender's
        # trip ends the run (aborted) instead of recording the same experiment again
        yield from bps.clear_checkpoint()
        yield from bps.wait_for([experiment])

    def announce():
        """Also when the run is aborted: wait for the experiment's end, announce its file."""
        task = box.get("task")
        if task is None:
            return
        if not task.done():  # the RunEngine stopped waiting: the motion stops too
            rt.latch.trip(safety.OPERATOR, "the RunEngine stopped waiting for record_experiment")
            yield from bps.wait_for([lambda: asyncio.shield(task)])
        if task.exception() is not None:
            return
        result: ExperimentResult = task.result()
        box["result"] = result
        if result.path is not None and result.path.exists():
            futs = yield from bps.wait_for(
                [lambda: asyncio.to_thread(file_streams, rig.name, result.path)]
            )
            streams = futs[0].result()
            for s in streams:
                yield from bps.declare_stream(s, name=s.name, collect=True)
            for s in streams:
                yield from bps.collect(s, name=s.name)
        rig.experiment.show(result)
        yield from bps.trigger_and_read([rig.experiment], name="experiment")

    _md = {
        "plan_name": "record_experiment",
        "plan_args": {"trajectory": exp.kind, "duration_s": exp.duration_s, "seed": seed},
        "experiment": exp.to_dict(),
        "experiment_description": describe(exp),
        "session_id": rt.session_id,
        "detectors": [rig.name],
        **(md or {}),
    }

    @bpp.run_decorator(md=_md)
    def inner():
        yield from bpp.finalize_wrapper(run(), announce())
        task = box["task"]
        if task.exception() is not None:
            raise task.exception()
        result: ExperimentResult = box["result"]
        if result.status != "complete":
            raise ExperimentNotComplete(result)
        return result

    return (yield from inner())
