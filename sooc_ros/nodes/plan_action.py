"""The planner's request handles: the action ``plan_motion`` (sooc_interfaces/action/PlanMotion)
and the service ``get_plan`` (sooc_interfaces/srv/GetPlan). A goal is the topic path's request
(initial state, covariance, target) with feedback at each solver iteration (core.methods: what a
method does not have at hand is NaN) and cancel between iterations;
the latest goal wins, as on the topic path: a new goal preempts the running one, which ends
ABORTED (error code PREEMPTED). A service call is the same request answered with its plan and status; it
waits in the latest-wins queue like a topic request (superseded by a newer one while it waits).
Either plan is also published on the planner's topics, like any other."""
from __future__ import annotations

import dataclasses
import threading
from typing import Callable, Optional

import numpy as np
from rclpy.action import ActionServer, CancelResponse, GoalResponse
from rclpy.callback_groups import ReentrantCallbackGroup
from rclpy.task import Future
from sooc_interfaces.action import PlanMotion
from sooc_interfaces.msg import PlanStatus
from sooc_interfaces.srv import GetPlan

from .. import contract as T
from ..planning import PlanOutcome, PlanRequest, refusal_code, refused_as
from . import conversions as C

__all__ = ["GetPlanServer", "PlanMotionServer", "status_message", "typed_status", "INACTIVE"]

INACTIVE = ("INACTIVE: the planner is not active (a managed node: `ros2 lifecycle set <node> activate`); "
            "the request is not planned")

LEVELS = {"OK": PlanStatus.OK, "WARN": PlanStatus.WARN, "ERROR": PlanStatus.ERROR}


def typed_status(node, level: str, error: str, message: str, request_stamp: tuple, model: str,
                 values: dict) -> PlanStatus:
    """A status as sooc_interfaces/msg/PlanStatus: error is its error-code name (contract.ERROR_CODES);
    values: solve_time_s and cost where known."""
    st = PlanStatus()
    st.header.stamp = node.get_clock().now().to_msg()
    st.request_stamp = C.to_time(request_stamp)
    st.level, st.message, st.model = LEVELS.get(level, PlanStatus.ERROR), message, model
    st.error_code = T.error_code(error)
    st.error_msg = "" if error == "NONE" else message
    st.solve_time = float(values.get("solve_time_s", 0.0) or 0.0)
    cost = values.get("cost")
    st.cost = float(cost) if isinstance(cost, (int, float)) else float("nan")
    return st


# not logged here: latest-wins shedding, counted in the status (superseded_total; a line per
# request at 1 kHz cost the intake a third of its statuses), and cancels, which the action server
# logs once, saying whether the goal was cancelled or preempted
UNLOGGED_ERRORS = ("SUPERSEDED", "CANCELED", "PREEMPTED")


def log_outcome(node, level: str, error: str, message: str, stamp: tuple, what: str = "request") -> None:
    """The node's WARN line, with the request's stamp, of an outcome that is not a plan: a
    refusal, a solver failure or a timeout (successes are logged with the plan)."""
    if level == "OK" or error in UNLOGGED_ERRORS:
        return
    head = error or level
    node.get_logger().warning(f"{what} {C.stamp_str(stamp)}: "
                              + (message if message.startswith(head) else f"{head}: {message}"))


def status_message(node, out: PlanOutcome, model: str) -> PlanStatus:
    """A plan outcome as sooc_interfaces/msg/PlanStatus."""
    return typed_status(node, out.level, out.error, out.message, out.request.stamp, model,
                        {**out.values, "cost": float(out.plan.cost) if out.plan is not None else None})


# s a finished goal's result stays with the server for a late get_result (rclpy's default, 900 s,
# kept every plan of a long run of goals: memory grew with the goals served)
RESULT_TIMEOUT = 60


class PlanMotionServer:
    """The action server of a planner node. submit(request) hands a PlanRequest to the node's
    solve worker; the node calls finish(request, outcome) when its plan (or refusal) is out."""

    def __init__(self, node, submit: Callable[[PlanRequest], None], make_request: Callable[..., PlanRequest],
                 model: str, frame: str) -> None:
        self.node, self._submit, self._make_request = node, submit, make_request
        self.model, self.frame = model, frame
        self._lock = threading.Lock()
        self._active: Optional[dict] = None  # the goal now served: {"handle", "request", "preempted"}
        self.server = ActionServer(node, PlanMotion, T.PLAN_ACTION, execute_callback=self._execute,
                                   goal_callback=self._goal,
                                   cancel_callback=lambda handle: CancelResponse.ACCEPT,
                                   result_timeout=RESULT_TIMEOUT)

    def _goal(self, goal) -> GoalResponse:
        """Accepted while the node serves (a managed node that is not active rejects it, as
        nav2's servers do)."""
        if getattr(self.node, "serving", True):
            return GoalResponse.ACCEPT
        self.node.get_logger().warning(f"plan_motion goal {C.stamp_str(C.stamp_tuple(goal.initial_state.header.stamp))}: "
                                       f"rejected: {INACTIVE}")
        return GoalResponse.REJECT

    async def _execute(self, handle):
        entry = {"handle": handle, "preempted": False}
        req = request_of(self._make_request, handle.request)
        req.cancelled = lambda: ("CANCELED" if handle.is_cancel_requested
                                 else "PREEMPTED" if entry["preempted"] else None)
        req.progress = lambda method, it, primal, dual, objective: self._feedback(entry, method, it, primal, dual,
                                                                                  objective)
        done = awaitable(self.node, req)
        with self._lock:  # latest wins: the goal served until now is preempted
            if self._active is not None:
                self._active["preempted"] = True
            self._active = entry
        try:
            refusal = self._check(req)
            if refusal is not None:  # (a solved goal's outcome is logged where it is published)
                log_outcome(self.node, refusal.level, refusal.error, refusal.message, req.stamp,
                            "plan_motion goal")
            out = refusal if refusal is not None else await self._solved(req, done)
        finally:
            with self._lock:
                if self._active is entry:
                    self._active = None
        if out.plan is None and out.error in ("CANCELED", "PREEMPTED", "SUPERSEDED"):
            if handle.is_cancel_requested:  # asked to cancel: CANCELED, also when a newer goal came first
                out = dataclasses.replace(out, error="CANCELED")
            elif entry["preempted"]:
                out = dataclasses.replace(out, error="PREEMPTED", message=f"preempted by a newer goal ({out.message})")
        result = PlanMotion.Result()
        result.status = status_message(self.node, out, self.model)
        result.error_code, result.error_msg = result.status.error_code, result.status.error_msg
        if out.plan is not None:
            result.plan = C.plan_message(out.plan, out.request.stamp, self.model, self.frame, out.outputs)
            handle.succeed()
        elif handle.is_cancel_requested:
            handle.canceled()
            self.node.get_logger().info(f"plan_motion goal {C.stamp_str(req.stamp)}: canceled")
        else:
            if out.error == "PREEMPTED":
                self.node.get_logger().info(f"plan_motion goal {C.stamp_str(req.stamp)}: preempted by a newer goal")
            handle.abort()
        return result

    def _check(self, req: PlanRequest) -> Optional[PlanOutcome]:
        return checked(self.node, req, "plan_motion goal initial_state")

    async def _solved(self, req: PlanRequest, done: Future) -> PlanOutcome:
        self._submit(req)
        return await done

    def _feedback(self, entry: dict, method: str, it: int, primal: float, dual: float, objective: float) -> None:
        fb = PlanMotion.Feedback()
        fb.method, fb.iteration = method, int(it)
        fb.primal_infeasibility, fb.dual_infeasibility = float(primal), float(dual)
        fb.objective = float(objective)
        entry["handle"].publish_feedback(fb)

    @staticmethod
    def finish(req: PlanRequest, out: PlanOutcome) -> None:
        """The node's answer to a request of this server (any other request: nothing)."""
        done = getattr(req, "done", None)
        if done is not None and not done.done():
            done.set_result(out)

    def destroy(self) -> None:
        self.server.destroy()


def request_of(make_request: Callable[..., PlanRequest], goal) -> PlanRequest:
    """A PlanMotion goal's or GetPlan request's PlanRequest (empty covariance or target: None)."""
    cov = None if len(goal.covariance) == 0 else np.asarray(goal.covariance, float)
    if cov is not None:  # n x n row-major, as initial_covariance's data: the service checks n
        k = int(round(np.sqrt(cov.size)))
        cov = cov.reshape(k, k) if k * k == cov.size else cov
    target = None if len(goal.target) == 0 else list(goal.target)  # a point (x, y, z): never padded
    return make_request(goal.initial_state, cov, target)


def awaitable(node, req: PlanRequest) -> Future:
    """The future the node's finish() completes with the request's outcome (req.done)."""
    done = Future(executor=node.executor)
    done.add_done_callback(lambda _: None)  # (wakes the executor when the worker finishes it)
    req.done = done
    return done


def checked(node, req: PlanRequest, field: str) -> Optional[PlanOutcome]:
    """None if the node's planning service takes the request, else its refusal (INVALID_STATE,
    INVALID_COVARIANCE, INVALID_TARGET or INVALID_REQUEST)."""
    if not getattr(node, "serving", True):
        return PlanOutcome(req, None, "ERROR", "INACTIVE", INACTIVE)
    try:
        with refused_as("INVALID_STATE"):
            C.checked_stamp(req.stamp, field)
        node.service.validate(req)
    except ValueError as exc:
        return PlanOutcome(req, None, "ERROR", refusal_code(exc), str(exc))
    return None


class GetPlanServer:
    """The one-shot service of a planner node: a request waits for its outcome (an async callback:
    the executor serves other callbacks meanwhile) and the response carries the typed plan and
    status. Its plan is finished by PlanMotionServer.finish, as a goal's."""

    def __init__(self, node, submit: Callable[[PlanRequest], None], make_request: Callable[..., PlanRequest],
                 model: str, frame: str) -> None:
        self.node, self._submit, self._make_request = node, submit, make_request
        self.model, self.frame = model, frame
        # reentrant: a call waits for its plan in a coroutine, which holds a mutually exclusive
        # group (the node's default) until it returns, so the next call, parameter sets and the
        # other topics would wait for that plan
        self.server = node.create_service(GetPlan, T.GET_PLAN, self._call,
                                          callback_group=ReentrantCallbackGroup())

    async def _call(self, request, response):
        req = request_of(self._make_request, request)
        out = checked(self.node, req, "get_plan initial_state")
        if out is not None:
            log_outcome(self.node, out.level, out.error, out.message, req.stamp, "get_plan request")
        else:
            done = awaitable(self.node, req)
            self._submit(req)
            out = await done
        response.status = status_message(self.node, out, self.model)
        response.error_code, response.error_msg = response.status.error_code, response.status.error_msg
        if out.plan is not None:
            response.plan = C.plan_message(out.plan, out.request.stamp, self.model, self.frame, out.outputs)
        return response

    def destroy(self) -> None:
        self.node.destroy_service(self.server)
