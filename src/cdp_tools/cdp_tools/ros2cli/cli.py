"""The command line: one argparse sub-command per verb, and main."""
from __future__ import annotations

import argparse
import os
import sys

from .common import CliError, DEFAULT_SPIN_TIME, DEFAULT_TIMEOUT
from .run import cmd_run
from .topic import cmd_topic_echo, cmd_topic_hz, cmd_topic_info, cmd_topic_list, cmd_topic_pub
from .service import cmd_service_call, cmd_service_list
from .param import cmd_param_describe, cmd_param_dump, cmd_param_get, cmd_param_list, cmd_param_set
from .node import cmd_node_info, cmd_node_list
from .interface import cmd_interface_show
from .bag import cmd_bag_info, cmd_bag_play, cmd_bag_record, cmd_bag_reindex
from .lifecycle import cmd_lifecycle_get, cmd_lifecycle_list, cmd_lifecycle_nodes, cmd_lifecycle_set
from .action import cmd_action_info, cmd_action_list, cmd_action_send_goal


def _add_spin_time(parser):
    parser.add_argument("--spin-time", type=float, default=DEFAULT_SPIN_TIME,
                        help="seconds to wait for discovery (default: %(default)s)")
    parser.add_argument("--no-daemon", action="store_true",
                        help="accepted for ros2cli compatibility (there is no daemon)")


def _add_timeout(parser, default=DEFAULT_TIMEOUT, what="the node"):
    parser.add_argument("--timeout", type=float, default=default,
                        help=f"seconds to wait for {what} (default: %(default)s)")


def _add_qos(parser):
    parser.add_argument("--qos-profile", choices=["system_default", "sensor_data"],
                        help="base QoS profile")
    parser.add_argument("--qos-depth", type=int, default=10, help="queue depth (default: 10)")
    parser.add_argument("--qos-history", choices=["system_default", "keep_last", "keep_all"])
    parser.add_argument("--qos-reliability",
                        choices=["system_default", "reliable", "best_effort"],
                        help="default: match the publishers")
    parser.add_argument("--qos-durability",
                        choices=["system_default", "transient_local", "volatile"],
                        help="default: match the publishers")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="ros2", description="ros2 is an extensible command-line tool for ROS 2 "
        "(the CDP stack's own subset of ros2cli).")
    verbs = parser.add_subparsers(title="Commands", metavar="<command>")

    run = verbs.add_parser("run", help="Run a package specific executable")
    run.add_argument("--prefix", help="prefix command, e.g. 'gdb -ex run --args'")
    run.add_argument("package", help="name of the ROS package")
    run.add_argument("executable", help="name of the executable")
    run.add_argument("argv", nargs=argparse.REMAINDER,
                     help="arguments passed on to the executable (e.g. --ros-args ...)")
    run.set_defaults(func=cmd_run)

    topic = verbs.add_parser("topic", help="Various topic related sub-commands")
    topic_cmds = topic.add_subparsers(title="Commands", metavar="<command>")
    p = topic_cmds.add_parser("list", help="Output a list of available topics")
    p.add_argument("-t", "--show-types", action="store_true", help="also show the types")
    p.add_argument("-c", "--count-topics", action="store_true", help="only print the count")
    p.add_argument("--include-hidden-topics", action="store_true")
    _add_spin_time(p)
    p.set_defaults(func=cmd_topic_list)

    p = topic_cmds.add_parser("echo", help="Output messages from a topic")
    p.add_argument("topic_name", help="name of the topic, e.g. /chatter")
    p.add_argument("message_type", nargs="?",
                   help="type, e.g. std_msgs/msg/String (default: from the graph)")
    p.add_argument("--once", action="store_true", help="print the first message and exit")
    p.add_argument("--no-arr", action="store_true", help="don't print array fields")
    p.add_argument("--no-str", action="store_true", help="don't print string fields")
    p.add_argument("--field", help="print only this (dotted) field, e.g. pose.position")
    p.add_argument("-l", "--truncate-length", type=int, default=None,
                   help="cut arrays and strings after this many elements (default: print "
                        "everything)")
    p.add_argument("-f", "--full-length", action="store_true",
                   help="print arrays and strings in full (the default here)")
    _add_qos(p)
    _add_spin_time(p)
    _add_timeout(p, what="a publisher when no type is given")
    p.set_defaults(func=cmd_topic_echo)

    p = topic_cmds.add_parser("hz", help="Print the average publishing rate to screen")
    p.add_argument("topic_name")
    p.add_argument("-w", "--window", type=int, default=10000,
                   help="number of messages the statistics cover (default: %(default)s)")
    _add_qos(p)
    _add_timeout(p, what="the topic")
    p.set_defaults(func=cmd_topic_hz)

    p = topic_cmds.add_parser("info", help="Print information about a topic")
    p.add_argument("topic_name")
    p.add_argument("-v", "--verbose", action="store_true",
                   help="list the nodes and QoS of every endpoint")
    _add_spin_time(p)
    _add_timeout(p, what="the topic")
    p.set_defaults(func=cmd_topic_info)

    p = topic_cmds.add_parser("pub", help="Publish a message to a topic")
    p.add_argument("topic_name")
    p.add_argument("message_type", help="e.g. std_msgs/msg/String")
    p.add_argument("values", nargs="?", default="", help="YAML, e.g. \"{data: hello}\"")
    p.add_argument("-r", "--rate", type=float, default=1.0, help="Hz (default: 1)")
    p.add_argument("-1", "--once", action="store_true", help="publish one message and exit")
    p.add_argument("-t", "--times", type=int, default=0, help="publish this many and exit")
    p.add_argument("-w", "--wait-matching-subscriptions", type=int, default=None,
                   help="wait for this many subscriptions (default: 1 with --once/--times)")
    p.add_argument("-p", "--print", dest="print_nth", type=int, default=1,
                   help="print every N-th message, 0 for none (default: 1)")
    p.add_argument("--keep-alive", type=float, default=0.1,
                   help="seconds to stay up after the last message (default: 0.1)")
    _add_qos(p)
    p.set_defaults(func=cmd_topic_pub)

    service = verbs.add_parser("service", help="Various service related sub-commands")
    service_cmds = service.add_subparsers(title="Commands", metavar="<command>")
    p = service_cmds.add_parser("list", help="Output a list of available services")
    p.add_argument("-t", "--show-types", action="store_true")
    p.add_argument("-c", "--count-services", action="store_true")
    p.add_argument("--include-hidden-services", action="store_true")
    _add_spin_time(p)
    p.set_defaults(func=cmd_service_list)

    p = service_cmds.add_parser("call", help="Call a service")
    p.add_argument("service_name", help="e.g. /replay/sample_batch")
    p.add_argument("service_type", help="e.g. std_srvs/srv/SetBool")
    p.add_argument("values", nargs="?", default="", help="YAML request, e.g. \"{data: true}\"")
    p.add_argument("-r", "--rate", type=float, default=None, help="repeat at this rate (Hz)")
    _add_timeout(p, what="the service")
    p.add_argument("--response-timeout", type=float, default=None,
                   help="seconds to wait for the response (default: forever)")
    p.set_defaults(func=cmd_service_call)

    param = verbs.add_parser("param", help="Various param related sub-commands")
    param_cmds = param.add_subparsers(title="Commands", metavar="<command>")
    p = param_cmds.add_parser("list", help="Output a list of available parameters")
    p.add_argument("node_name", nargs="?", help="node (default: all nodes)")
    p.add_argument("--param-type", action="store_true", help="also print the types")
    p.add_argument("--param-prefixes", nargs="+", default=[], help="only these prefixes")
    _add_spin_time(p)
    _add_timeout(p)
    p.set_defaults(func=cmd_param_list)

    p = param_cmds.add_parser("get", help="Get parameter")
    p.add_argument("node_name")
    p.add_argument("parameter_name")
    p.add_argument("--hide-type", action="store_true", help="print only the value")
    _add_timeout(p)
    p.set_defaults(func=cmd_param_get)

    p = param_cmds.add_parser("set", help="Set parameter")
    p.add_argument("node_name")
    p.add_argument("parameter_name")
    p.add_argument("value", help="parsed as YAML: 5, 0.5, true, text, [1, 2]")
    _add_timeout(p)
    p.set_defaults(func=cmd_param_set)

    p = param_cmds.add_parser("dump", help="Print the parameters of a node as YAML")
    p.add_argument("node_name")
    _add_timeout(p)
    p.set_defaults(func=cmd_param_dump)

    p = param_cmds.add_parser("describe", help="Show descriptive information about params")
    p.add_argument("node_name")
    p.add_argument("parameter_names", nargs="+")
    _add_timeout(p)
    p.set_defaults(func=cmd_param_describe)

    node = verbs.add_parser("node", help="Various node related sub-commands")
    node_cmds = node.add_subparsers(title="Commands", metavar="<command>")
    p = node_cmds.add_parser("list", help="Output a list of available nodes")
    p.add_argument("-a", "--all", action="store_true", help="also hidden nodes")
    p.add_argument("-c", "--count-nodes", action="store_true")
    _add_spin_time(p)
    p.set_defaults(func=cmd_node_list)

    p = node_cmds.add_parser("info", help="Output information about a node")
    p.add_argument("node_name")
    p.add_argument("--include-hidden", action="store_true")
    _add_spin_time(p)
    _add_timeout(p)
    p.set_defaults(func=cmd_node_info)

    interface = verbs.add_parser("interface", help="Show information about ROS interfaces")
    interface_cmds = interface.add_subparsers(title="Commands", metavar="<command>")
    p = interface_cmds.add_parser("show", help="Output the interface definition")
    p.add_argument("type", help="e.g. std_msgs/msg/String or std_srvs/srv/SetBool")
    p.add_argument("--no-comments", action="store_true")
    p.set_defaults(func=cmd_interface_show)

    lifecycle = verbs.add_parser("lifecycle", help="Various lifecycle related sub-commands")
    lifecycle_cmds = lifecycle.add_subparsers(title="Commands", metavar="<command>")
    p = lifecycle_cmds.add_parser("nodes", help="Output a list of nodes with lifecycle")
    p.add_argument("-a", "--include-hidden-nodes", action="store_true",
                   help="also hidden nodes")
    p.add_argument("-c", "--count-nodes", action="store_true", help="only print the count")
    _add_spin_time(p)
    p.set_defaults(func=cmd_lifecycle_nodes)

    p = lifecycle_cmds.add_parser("get", help="Get lifecycle state for one or more nodes")
    p.add_argument("node_name", nargs="?", help="the node (default: every lifecycle node)")
    p.add_argument("--include-hidden-nodes", action="store_true")
    _add_spin_time(p)
    _add_timeout(p)
    p.set_defaults(func=cmd_lifecycle_get)

    p = lifecycle_cmds.add_parser("set", help="Trigger lifecycle state transition")
    p.add_argument("node_name")
    p.add_argument("transition", help="label or id, e.g. configure or 1")
    _add_timeout(p)
    p.set_defaults(func=cmd_lifecycle_set)

    p = lifecycle_cmds.add_parser("list", help="Output a list of available transitions")
    p.add_argument("node_name")
    p.add_argument("-a", "--all", action="store_true",
                   help="every transition of the state machine, not only those from the "
                        "current state")
    _add_timeout(p)
    p.set_defaults(func=cmd_lifecycle_list)

    action = verbs.add_parser("action", help="Various action related sub-commands")
    action_cmds = action.add_subparsers(title="Commands", metavar="<command>")
    p = action_cmds.add_parser("list", help="Output a list of action names")
    p.add_argument("-t", "--show-types", action="store_true", help="also show the types")
    p.add_argument("-c", "--count-actions", action="store_true", help="only print the count")
    _add_spin_time(p)
    p.set_defaults(func=cmd_action_list)

    p = action_cmds.add_parser("info", help="Print information about an action")
    p.add_argument("action_name", help="e.g. /reach_goal")
    p.add_argument("-t", "--show-types", action="store_true", help="also show the types")
    p.add_argument("-c", "--count", action="store_true",
                   help="only the numbers of clients and servers")
    _add_spin_time(p)
    _add_timeout(p, what="the action")
    p.set_defaults(func=cmd_action_info)

    p = action_cmds.add_parser("send_goal", help="Send an action goal")
    p.add_argument("action_name", help="e.g. /reach_goal")
    p.add_argument("action_type", help="e.g. cdp_msgs/action/ReachGoal")
    p.add_argument("goal", help="YAML goal, e.g. \"{desired_goal: [1.3, 0.75, 0.55]}\"")
    p.add_argument("-f", "--feedback", action="store_true", help="print the feedback")
    _add_timeout(p, what="the action server (and, after Ctrl-C, the cancel)")
    p.set_defaults(func=cmd_action_send_goal)

    bag = verbs.add_parser("bag", help="Various rosbag related sub-commands")
    bag_cmds = bag.add_subparsers(title="Commands", metavar="<command>")
    p = bag_cmds.add_parser("record", help="Record ROS data to a bag (MCAP storage)")
    p.add_argument("topics", nargs="*", help="topics to record, e.g. /chatter")
    p.add_argument("-a", "--all", action="store_true", help="record every topic")
    p.add_argument("--include-hidden-topics", action="store_true",
                   help="with --all, also hidden topics")
    p.add_argument("-o", "--output", help="bag folder to write (must not exist, or be empty; "
                                          "default: rosbag2_<date>-<time>)")
    p.add_argument("-b", "--max-bag-size", type=int, default=0,
                   help="bytes after which a new .mcap file is started (default: 0, never)")
    p.add_argument("-d", "--max-duration", type=float, default=0.0,
                   help="stop after this many seconds (default: 0, at Ctrl-C)")
    p.add_argument("-p", "--polling-interval", type=float, default=0.1,
                   help="seconds between looks for new topics (default: %(default)s)")
    p.set_defaults(func=cmd_bag_record)
    p = bag_cmds.add_parser("play", help="Play back ROS data from a bag")
    p.add_argument("bag", help="Bag to open")
    p.add_argument("-r", "--rate", type=float, default=1.0,
                   help="rate at which to play back messages (default: %(default)s)")
    p.add_argument("--topics", nargs="+", default=[], help="play only these topics")
    p.add_argument("-m", "--remap", nargs="+", default=[], metavar="FROM:=TO",
                   help="publish a recorded topic under another name, e.g. "
                        "/episodes:=/cdp_ab12/episodes")
    p.add_argument("--no-loss", action="store_true",
                   help="ignore the recorded timing: publish as fast as the matched "
                        "subscriptions acknowledge (reliable; each subscriber's history "
                        "must hold twice --ack-window messages)")
    p.add_argument("--ack-window", type=int, default=100, metavar="N",
                   help="with --no-loss, messages sent before waiting for their "
                        "acknowledgements (default: %(default)s; the replay node keeps 2000)")
    p.add_argument("--wait-for-subscriptions", type=int, default=0, metavar="N",
                   help="publish a topic's first message once it has N matched "
                        "subscriptions (a latched topic, as the bag's QoS says, at once: a "
                        "TaskSpec then starts the nodes that subscribe to the rest)")
    _add_timeout(p, default=60.0, what="the subscriptions")
    p.set_defaults(func=cmd_bag_play)
    p = bag_cmds.add_parser("info", help="Print information about a bag to the screen")
    p.add_argument("bag", help="Bag to open (a rosbag2 folder with MCAP storage)")
    p.set_defaults(func=cmd_bag_info)
    p = bag_cmds.add_parser("reindex", help="Rebuild a bag's summaries and metadata.yaml from "
                                            "its files (after a killed recording)")
    p.add_argument("bag", help="Bag to reindex")
    p.set_defaults(func=cmd_bag_reindex)

    for sub in (topic, service, param, node, interface, lifecycle, action, bag):
        sub.set_defaults(func=None, _help=sub.print_help)
    parser.set_defaults(func=None, _help=parser.print_help)
    return parser


#: Commands whose normal end is Ctrl-C: exit status 0 then.
_STREAMING = {cmd_topic_echo, cmd_topic_hz, cmd_topic_pub, cmd_bag_record}


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.func is None:
        args._help(sys.stderr)
        return 2
    try:
        return args.func(args) or 0
    except CliError as exc:
        print(exc, file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 0 if args.func in _STREAMING else 130
    except BrokenPipeError:  # e.g. `ros2 topic echo /x | head`: stop quietly
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except Exception as exc:  # rclpy is imported lazily: `ros2 run` does not need it
        if type(exc).__name__ != "ExternalShutdownException":  # Ctrl-C / SIGTERM in a spin
            raise
        return 0 if args.func in _STREAMING else 130
