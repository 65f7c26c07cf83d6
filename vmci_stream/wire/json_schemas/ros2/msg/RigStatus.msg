# One rig's health in `vmci serve`, every metrics interval: the JSON metrics (schemas/metrics.schema.json),
# summed up as a typed message. Counters are totals since the service started; latencies cover the interval and
# are NaN when nothing was measured in it.

std_msgs/Header header          # stamp: the service's wall clock when it measured; frame_id: empty
string rig
uint64 run_id
uint64 epoch
uint64 sequence                 # +1 for every status of this rig
float64 interval_s              # wall time the latencies cover
uint64 frames_in                # payloads received on the rig's frames key
uint64 frames_accepted
uint64 dropped                  # frames missing from the rig's frame-number sequence
uint64 occluded_frames          # accepted frames whose hand marker was occluded
uint64 gaps                     # occlusion gaps
uint64 rejected                 # rejected payloads, every kind together (the JSON metrics count each kind)
uint64 queue_depth              # payloads of this rig waiting in the service now
uint64 queue_dropped            # payloads of this rig dropped from the service's full queues
uint64 events_published
float64 latency_p50_ms          # triggering frame's arrival to event publication
float64 latency_p99_ms
float64 latency_max_ms
uint64 alive_particles          # hypotheses the rig's segmenter keeps now
uint64 state_bytes              # segmenter state memory of the rig
uint64 live_rigs                # rigs the service holds state for now
