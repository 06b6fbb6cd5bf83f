# State of the replay node, published periodically and after each change of the density model.

# Episodes and transitions currently stored.
uint64 stored_episodes
uint64 stored_transitions
# Capacity in transitions.
uint64 capacity_transitions
# Live episodes accepted and episodes rejected over the run, across this node's restarts
# (a restarted node takes the counts of its snapshot and its episode log): accepted +
# preloaded is every episode the node ever stored, stored_episodes of them still held.
uint64 accepted_episodes
uint64 rejected_episodes
# Episodes taken from preloaded bags (the preload parameter) over the run.
uint64 preloaded_episodes
# Requests answered with success=false over the run.
uint64 rejected_requests
# Episodes and requests refused as not this run's (another run's, forged, altered or
# unsigned: cdp_core.auth), since the node started; not counted in the two above.
uint64 refused_not_this_run
# SampleBatch requests served.
uint64 batches_served
# Replay method in use: uniform, cdp, per or none.
string replay_method
# Reason of the most recent rejection ('' if none).
string last_rejection
# Reason of the most recent refusal as not this run's ('' if none).
string last_refusal
