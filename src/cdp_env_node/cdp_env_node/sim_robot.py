"""The simulation as a robot: a gymnasium goal env behind the policy node's topics, so that the
path from an exported policy to a robot is tested without hardware.

    ros2 run cdp_env_node sim_robot --ros-args -p env_id:=FetchReach-v4 -p episodes:=50

Each control step it publishes a GoalObservation on `observation` (stamped, numbered), waits
for the PolicyCommand answering it on `command` (at most command_timeout_s: one control
period by default) and steps the env with its action; a step without a timely, finite,
in-bound answer applies the hold (zero) action, as a robot whose controller missed a cycle
does, and is counted. At the env's control rate (25 Hz for Fetch) with realtime, or as fast as
the answers come. With episodes > 0 it first sends its first observation until a
command answers it (start-up costs no episode a step), then runs that many episodes (episode i
from env.reset(seed=seed + i)), prints one JSON line per episode (success at the last step, steps,
missed commands) and exits; with episodes 0 it steps until stopped and starts a new episode
when its `~/reset` service (std_srvs/Trigger) is called.
"""
from __future__ import annotations

import array
import json
import threading
import time

import numpy as np
import rclpy
from rclpy.node import Node
from std_srvs.srv import Trigger

from cdp_bridge.control import COMMAND_TOPIC, CONTROL_QOS, OBSERVATION_TOPIC
from cdp_bridge.nodeutil import (BackgroundSpin, ParameterError, check_params_files,
                                 declare_config, run_node)
from cdp_core.config import SimRobotConfig
from cdp_core.envs import make_env
from cdp_msgs.msg import GoalObservation, PolicyCommand


class SimRobot(Node):
    def __init__(self):
        super().__init__("sim_robot")
        check_params_files(self)
        c = self.config = declare_config(self, SimRobotConfig)
        try:
            self.env = make_env(c.env_id, indexed_lookups=True, env_kwargs=c.task.kwargs)
        except (ValueError, TypeError) as err:  # gymnasium's refusal, as a parameter's
            raise ParameterError(f"parameter env_id: {err}; it must name a registered goal "
                                 "env (FetchReach-v4, HandReach-v3, ...)") from err
        try:
            self.task = c.task.task_of(self.env, c.env_id)
        except ValueError as err:
            self.env.close()
            raise ParameterError(f"parameter task.*: {err}") from err
        e = self.task.episode
        self.period = 1.0 / (c.control_rate_hz or 1.0 / self.env.unwrapped.dt)
        self.timeout = c.command_timeout_s or self.period
        self.hold_action = np.zeros(e.action_dim, np.float32)
        self.lock = threading.Condition()
        self.answer: PolicyCommand | None = None
        self.waiting_for = -1
        self.sequence = 0
        self.reset_asked = False
        self.spin: BackgroundSpin | None = None
        self.obs_pub = self.create_publisher(GoalObservation, OBSERVATION_TOPIC, CONTROL_QOS)
        self.create_subscription(PolicyCommand, COMMAND_TOPIC, self.on_command, CONTROL_QOS)
        if c.episodes == 0:
            self.create_service(Trigger, "~/reset", self.on_reset)
        self.get_logger().info(
            f"{c.env_id} as a robot: '{self.obs_pub.topic_name}' out, "
            f"'{self.resolve_topic_name(COMMAND_TOPIC)}' in, {1 / self.period:g} Hz"
            f"{'' if c.realtime else ' at most (not realtime)'}, command timeout "
            f"{self.timeout * 1e3:g} ms")

    def on_command(self, msg: PolicyCommand) -> None:
        with self.lock:
            if msg.sequence == self.waiting_for and self.answer is None:
                self.answer = msg
                self.lock.notify_all()

    def on_reset(self, request, response):
        with self.lock:
            self.reset_asked = True
        response.success, response.message = True, "a new episode starts at the next step"
        return response

    def observe(self, obs: dict) -> None:
        msg = GoalObservation()
        msg.stamp = self.get_clock().now().to_msg()
        msg.sequence = self.sequence
        for name in ("observation", "achieved_goal", "desired_goal"):
            setattr(msg, name, array.array("f", np.asarray(obs[name], np.float32).tobytes()))
        with self.lock:
            self.waiting_for, self.answer = self.sequence, None
        self.obs_pub.publish(msg)

    def command(self) -> tuple[np.ndarray, str]:
        """The action answering the last observation, or the hold action and why."""
        deadline = time.monotonic() + self.timeout
        with self.lock:
            while self.answer is None:
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                self.lock.wait(left)
            answer, self.waiting_for = self.answer, -1
        self.sequence += 1
        if answer is None:
            return self.hold_action, "missed"
        action = np.asarray(answer.action, np.float32)
        bound = self.task.episode.max_abs_action
        if action.shape != self.hold_action.shape or not np.isfinite(action).all() or (
                np.abs(action).max() > bound):
            return self.hold_action, "refused"
        return action, "held" if answer.hold else ""

    def close(self) -> None:
        if self.spin is not None:
            self.spin.stop()
        self.env.close()
        self.destroy_node()

    def wait_for_policy(self) -> None:
        """Until a policy node subscribes and publishes (DDS matching, not a sleep)."""
        while rclpy.ok() and (self.obs_pub.get_subscription_count() == 0
                              or self.count_publishers(COMMAND_TOPIC) == 0):
            time.sleep(0.05)

    def wait_for_answer(self, obs: dict) -> None:
        """Sends the first observation again, under a new sequence number each time, until a
        command answers it. Matching on our side says nothing of the policy node's side or of
        its lifecycle: an observation it takes before it is active, or before its
        subscription knows our publisher, gets no answer, and the first step of the first
        episode would be a hold. A number it has acted on is not sent again: the node answers
        no sequence number twice (docs/contract.md), so the first step would be missed."""
        while rclpy.ok():
            self.observe(obs)
            with self.lock:
                answered = self.lock.wait_for(lambda: self.answer is not None, timeout=0.5)
                self.waiting_for = -1
            self.sequence += 1
            if answered:
                return

    def run(self) -> None:
        c = self.config
        self.spin = BackgroundSpin(self)
        self.wait_for_policy()
        episode, steps, tally = 0, 0, {"missed": 0, "refused": 0, "held": 0}
        obs, _ = self.env.reset(seed=c.seed)
        if c.episodes:  # counted episodes start with a policy node that answers
            self.wait_for_answer(obs)
        self.get_logger().info("a policy node is there: stepping")
        horizon = self.task.episode.horizon
        next_tick = time.monotonic()
        while rclpy.ok():
            with self.lock:
                reset, self.reset_asked = self.reset_asked, False
            if reset:
                episode += 1
                obs, _ = self.env.reset(seed=c.seed + episode)
                steps, tally = 0, dict.fromkeys(tally, 0)
            self.observe(obs)
            action, why = self.command()
            if why:
                tally[why] += 1
            obs, _, _, _, info = self.env.step(action)
            steps += 1
            if c.episodes and steps == horizon:
                success = info.get("is_success", info.get("success", 0.0))
                print(json.dumps({"episode": episode, "seed": c.seed + episode,
                                  "success": bool(success), "steps": steps, **tally}),
                      flush=True)
                episode += 1
                if episode == c.episodes:
                    return
                obs, _ = self.env.reset(seed=c.seed + episode)
                steps, tally = 0, dict.fromkeys(tally, 0)
            if c.realtime:
                next_tick += self.period
                time.sleep(max(0.0, next_tick - time.monotonic()))


def main(args=None):
    return run_node(args, SimRobot, SimRobot.run, SimRobot.close)


if __name__ == "__main__":
    main()
