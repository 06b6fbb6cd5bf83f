# State of the replay node, published periodically and after each change of the density model.

# Episodes and transitions currently stored.
uint64 stored_episodes
uint64 stored_transitions
# Capacity in transitions.
uint64 capacity_transitions
# Episodes accepted and rejected since the node started.
uint64 accepted_episodes
uint64 rejected_episodes
# Requests answered with success=false since the node started.
uint64 rejected_requests
# SampleBatch requests served.
uint64 batches_served
# Replay method in use: uniform, cdp, per or none.
string replay_method
# Reason of the most recent rejection ('' if none).
string last_rejection
