# The policy node's answer to one GoalObservation, on `command`: the action to apply, or the
# task's hold action with the reason the policy did not act.

# The stamp and sequence of the observation this answers (zero for a hold sent on its own:
# deactivation, a watchdog).
builtin_interfaces/Time stamp
uint64 sequence
# action_dim values, always finite and within +-max_abs_action of the task.
float32[] action
# True: `action` is the hold action (parameter hold_action, zeros by default), not the
# policy's: the observation was late, not finite, of the wrong size or outside the task's
# bounds, the policy gave no finite action, the node was deactivated, or observations stopped.
bool hold
# Why the node held ("" when the policy acted).
string reason
# The version of the policy that acted (the exported file's policy.version, or the live run's
# PolicyParams.version); -1 with no policy.
int64 policy_version
