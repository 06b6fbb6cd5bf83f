# Source this file to get the stack's environment in a shell: the venv, the colcon install
# space, and DDS kept on this machine.  `source scripts/env.sh`
# It is the one place the ROS domain id and discovery range are set; override either by
# exporting it before sourcing (see docs/networking.md).
_cdp_root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
export CDP_ROOT="$_cdp_root"
export ROS_DOMAIN_ID="${ROS_DOMAIN_ID:-42}"
export ROS_AUTOMATIC_DISCOVERY_RANGE="${ROS_AUTOMATIC_DISCOVERY_RANGE:-LOCALHOST}"
export RMW_IMPLEMENTATION="${RMW_IMPLEMENTATION:-rmw_fastrtps_cpp}"
# Faster discovery, a lease that outlasts short link cuts, and UDP sized for real networks
# (config/fastdds.xml, docs/networking.md).
export FASTRTPS_DEFAULT_PROFILES_FILE="${FASTRTPS_DEFAULT_PROFILES_FILE:-$_cdp_root/config/fastdds.xml}"
export PATH="$_cdp_root/.venv/bin:$PATH"
_cdp_install="$_cdp_root/${CDP_INSTALL_BASE:-install}"
if [[ -f "$_cdp_install/setup.bash" ]]; then
  # shellcheck disable=SC1091
  source "$_cdp_install/setup.bash"
fi
# The venv holds the ROS wheels' share/ (std_msgs, ...): ament_index must see it.
case ":${AMENT_PREFIX_PATH:-}:" in
  *":$_cdp_root/.venv:"*) ;;
  *) export AMENT_PREFIX_PATH="${AMENT_PREFIX_PATH:+$AMENT_PREFIX_PATH:}$_cdp_root/.venv" ;;
esac
# OSMesa unpacked by setup.sh when the system has none (software rendering, MUJOCO_GL=osmesa).
if [[ -d "$_cdp_root/.venv/lib/osmesa" ]]; then
  case ":${LD_LIBRARY_PATH:-}:" in
    *":$_cdp_root/.venv/lib/osmesa:"*) ;;
    *) export LD_LIBRARY_PATH="$_cdp_root/.venv/lib/osmesa${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}" ;;
  esac
fi
# Node output reaches its log line by line (the supervisor and `tail -F` follow it).
export PYTHONUNBUFFERED=1
# Readable times in every node's log lines (rclpy's default prints raw epoch seconds), so that
# what happened when lines up across nodes.
_cdp_log_format='[{severity}] [{date_time_with_ms}] [{name}]: {message}'
export RCUTILS_CONSOLE_OUTPUT_FORMAT="${RCUTILS_CONSOLE_OUTPUT_FORMAT:-$_cdp_log_format}"
unset _cdp_root _cdp_install _cdp_log_format
