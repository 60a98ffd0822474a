"""``select_action`` with the next plan computed in the background (``config.replan_lead_steps = k``).

Algorithm 1 plans at every ``t mod H = 0`` and executes the plan's first ``H`` steps; on a CPU the plan
takes longer than a control tick, so computed in line it stalls the tick it lands on. Here:

* the episode's first plan is computed in line (nothing is queued yet);
* on the tick that leaves ``k`` steps of the current plan to execute, the next plan is started in a
  background thread from that tick's observation history (:class:`PlanJob`);
* when the current plan's ``H`` steps are spent and the next plan is ready, it is swapped in at its step
  for the current tick: a plan started at tick ``s`` holds actions for ticks ``s, s + 1, ...``, so its
  first ``k + 1`` steps (ticks already executed from the previous plan) are skipped and steps
  ``k + 1 .. k + H`` are executed, ``H`` per plan as in Algorithm 1;
* a plan not ready in time: the previous plan's remaining steps (``H .. T - 1``) continue, one per tick,
  and the overrun is logged; a late plan is swapped in at its step for the tick it arrives on and
  executes at most ``H`` steps. Only when the previous plan's ``T`` steps are all spent does a tick wait
  for it (logged as a warning).

Depth frames (``observation.images.depth``) arriving while a plan is in flight are held and fused into
the scene TSDF after it finished, so every plan reads one consistent scene. :meth:`reset` (LeRobot's
inference engine calls ``policy.reset()`` at every episode start) waits for a plan in flight and drops it.
Each background plan draws its noise from a generator seeded on the control thread, so a run is
reproducible given the global seed and the order of the ticks. With ``threaded = False`` the plans are
computed in line when they are started (the same schedule without a thread: deterministic, for tests).
"""

from __future__ import annotations

import logging
import os
import sys
import threading
import time
from typing import Any

import torch
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.policies.utils import populate_queues
from torch import Tensor

from lerobot_egoavflow.features import CAMERA_POSE, DEPTH, FLOW, STATE

logger = logging.getLogger(__name__)

OBSERVATION_KEYS = (STATE, FLOW, CAMERA_POSE)
SWITCH_INTERVAL_S = 1e-3  # the interpreter's GIL switch interval while plans run in the background
# The plan thread's niceness above the control thread's: when both want a core the scheduler runs the
# control loop first (benchmarks/bench_deploy.py compares 0 and 10).
PLAN_THREAD_NICE = 10
MAX_HELD_DEPTH_FRAMES = 4  # depth frames held while a plan is in flight (the latest ones)


def _lower_thread_priority(increment: int) -> None:
    """Raise the calling thread's niceness by ``increment`` (Linux: a thread id is a process id to
    ``setpriority``); elsewhere nothing."""
    try:
        tid = threading.get_native_id()
        os.setpriority(os.PRIO_PROCESS, tid, min(19, os.getpriority(os.PRIO_PROCESS, tid) + increment))
    except (AttributeError, OSError):
        pass


class PlanJob:
    """One plan computed from a fixed observation history, in a daemon thread or in line."""

    def __init__(
        self,
        policy: PreTrainedPolicy,
        history: dict[str, Tensor],
        tick: int,
        generator: torch.Generator,
        threaded: bool,
        nice: int = 0,
    ):
        self.nice = nice  # the thread's niceness above the process's (Linux), so the control loop goes first
        self.tick = tick  # the control tick whose observation the plan is computed from
        self.due_tick: int | None = None  # the tick it is swapped in at when it is on time
        self.started = time.perf_counter()
        self.seconds: float | None = None  # computing time, once finished
        self.actions: Tensor | None = None
        self.plan: Any | None = None
        self.error: BaseException | None = None
        self._done = threading.Event()
        self._policy, self._history, self._generator = policy, history, generator
        self._inference_mode = torch.is_inference_mode_enabled()  # as the caller (LeRobot's engine: on)
        if threaded:
            self._thread: threading.Thread | None = threading.Thread(
                target=self._run, name="egoavflow-replan", daemon=True
            )
            self._thread.start()
        else:
            self._thread = None
            self._run()

    def _run(self) -> None:
        if self._thread is not None and self.nice > 0:
            _lower_thread_priority(self.nice)
        try:
            with torch.inference_mode(self._inference_mode):
                self.actions = self._policy.predict_action_chunk(self._history, generator=self._generator)
                self.plan = self._policy.last_plan  # only plan jobs call predict_action_chunk here
        except BaseException as e:  # re-raised on the control thread when the plan is collected
            self.error = e
        finally:
            self.seconds = time.perf_counter() - self.started
            self._done.set()

    def done(self) -> bool:
        return self._done.is_set()

    def wait(self) -> None:
        self._done.wait()

    def result(self) -> Tensor:
        """The plan's normalised actions ``(B, T, 19)``; waits for it; raises the plan's error."""
        self.wait()
        if self.error is not None:
            raise RuntimeError(f"the background replan started at tick {self.tick} failed") from self.error
        assert self.actions is not None
        return self.actions


class BackgroundReplanner:
    """The action queue of :meth:`EgoAVFlowPolicy.select_action` with background replanning (see the
    module docstring); ``lead_steps`` is ``config.replan_lead_steps``."""

    def __init__(
        self, policy: PreTrainedPolicy, lead_steps: int, threaded: bool = True, nice: int = PLAN_THREAD_NICE
    ):
        self.policy = policy
        self.lead_steps = int(lead_steps)
        self.threaded = threaded
        self.nice = nice  # the plan thread's niceness above the control thread's (Linux)
        if threaded and torch.get_num_threads() != 1:
            # Two Python threads share torch's intra-op pool: with more than one thread each, they
            # oversubscribe the cores, and code that changes the setting around a call (the kinematics)
            # would change it under the other thread.
            logger.info("background replanning: torch intra-op threads %d -> 1", torch.get_num_threads())
            torch.set_num_threads(1)
        if threaded and sys.getswitchinterval() > SWITCH_INTERVAL_S:
            # The plan's many small torch ops and the control thread's (IK) take turns at the GIL; at
            # Python's default 5 ms a control-thread op can wait 5 ms for it after each release.
            sys.setswitchinterval(SWITCH_INTERVAL_S)
        self.reset()

    def reset(self) -> None:
        """A new episode: wait for a plan in flight (it reads the planner, which the episode resets) and
        drop it, with the queued plan and held depth frames."""
        job = getattr(self, "job", None)
        if job is not None and not job.done():
            logger.info("episode reset: waiting for the background plan started at tick %d", job.tick)
            job.wait()
        self.job: PlanJob | None = None
        self.chunk: Tensor | None = None  # the plan being executed, (B, T, 19) normalised
        self.plan: Any | None = None  # its EgoAVFlowPlan (policy.last_plan is the latest one computed)
        self.index = 0  # its step for the next tick
        self.executed = 0  # steps executed from it
        self.limit = 0  # steps it executes when the next plan is on time (H, fewer for a late plan)
        self.tick = 0  # select_action calls since the reset
        self.held_depth: list[dict[str, Tensor]] = []
        # Per plan swapped in: tick started, tick swapped, computing time (s), ticks late, whether a tick
        # waited; the last one also as `last`.
        self.history: list[dict[str, float]] = []
        self.last: dict[str, float] | None = None
        self.overrun_ticks = 0  # ticks the previous plan continued past its H steps, this episode
        self.blocked_s = 0.0  # control-thread time spent waiting for plans, this episode

    # ------------------------------------------------------------------ the queue
    def select_action(self, batch: dict[str, Tensor], generator: torch.Generator | None) -> Tensor:
        """The next action ``(B, 19)`` for a checked one-step batch (``EgoAVFlowPolicy.select_action``)."""
        policy, cfg = self.policy, self.policy.config
        self._observe_depth(batch)
        policy._queues = populate_queues(
            policy._queues, {k: v for k, v in batch.items() if k in OBSERVATION_KEYS}
        )
        tick, self.tick = self.tick, self.tick + 1
        T = cfg.horizon
        if self.chunk is None:  # the episode's first plan: computed in line
            t0 = time.perf_counter()
            job = PlanJob(policy, self._history(), tick, self._generator(generator), threaded=False)
            self.blocked_s += time.perf_counter() - t0
            self._swap(job, tick, waited=True)
        elif self.job is not None and self.executed >= self.limit:
            if self.job.done() or self.index >= T:
                waited = not self.job.done()
                if waited:
                    logger.warning(
                        "replan overran: the plan started at tick %d is not ready at tick %d and the "
                        "previous plan's %d steps are spent; this tick waits for it",
                        self.job.tick,
                        tick,
                        T,
                    )
                t0 = time.perf_counter()
                self.job.wait()
                self.blocked_s += time.perf_counter() - t0
                self._swap(self.job, tick, waited)
            else:
                self.overrun_ticks += 1
                logger.warning(
                    "replan overran: the plan started at tick %d is not ready at tick %d (%.2f s so far); "
                    "the previous plan's step %d of %d continues",
                    self.job.tick,
                    tick,
                    time.perf_counter() - self.job.started,
                    self.index,
                    T,
                )
        action = self.chunk[:, self.index]
        self.index += 1
        self.executed += 1
        if self.job is None and self.queued <= self.lead_steps:
            self.job = PlanJob(
                policy, self._history(), tick, self._generator(generator), self.threaded, self.nice
            )
            self.job.due_tick = tick + self.queued + 1
        return action

    def _swap(self, job: PlanJob, tick: int, waited: bool) -> None:
        cfg = self.policy.config
        actions = job.result()
        skip = min(tick - job.tick, cfg.horizon - 1)  # its steps for ticks already executed
        late = 0 if job.due_tick is None else max(0, tick - job.due_tick)
        self.chunk, self.index, self.executed = actions, skip, 0
        self.limit = min(cfg.n_action_steps, cfg.horizon - skip)
        self.plan = job.plan
        self.job = None
        self.last = {
            "started_tick": float(job.tick),
            "swapped_tick": float(tick),
            "seconds": float(job.seconds or 0.0),
            "late_ticks": float(late),
            "waited": float(waited),
        }
        self.history.append(self.last)
        if late:
            logger.warning(
                "replan: the plan started at tick %d took %.2f s and came in at tick %d, %d tick(s) late",
                job.tick,
                self.last["seconds"],
                tick,
                late,
            )
        self._fuse_held_depth()

    def _history(self) -> dict[str, Tensor]:
        return {key: torch.stack(list(self.policy._queues[key]), dim=1) for key in OBSERVATION_KEYS}

    @staticmethod
    def _generator(generator: torch.Generator | None) -> torch.Generator:
        """The plan's own noise stream: the caller's generator, else one seeded from the global stream
        on the control thread (a background thread drawing from the global stream would interleave)."""
        if generator is not None:
            return generator
        seed = int(torch.randint(0, 2**62, (1,)).item())
        return torch.Generator().manual_seed(seed)

    # ------------------------------------------------------------------ scene
    def _observe_depth(self, batch: dict[str, Tensor]) -> None:
        if DEPTH not in batch:
            return
        frame = {DEPTH: batch[DEPTH], CAMERA_POSE: batch[CAMERA_POSE]}
        if self.job is not None and not self.job.done():
            self.held_depth = [*self.held_depth, frame][-MAX_HELD_DEPTH_FRAMES:]
            return
        self._fuse_held_depth()
        self.policy._observe_depth(frame)

    def _fuse_held_depth(self) -> None:
        held, self.held_depth = self.held_depth, []
        for frame in held:
            self.policy._observe_depth(frame)

    @property
    def queued(self) -> int:
        """Steps left of the current plan's on-time share (the action queue's length)."""
        return max(0, self.limit - self.executed)
