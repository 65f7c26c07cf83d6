# One change point in a rig's hand movement, as `vmci serve --ros2` publishes it: the JSON segment_event
# (vmci_stream/wire/messages.py, schemas/segment_event.schema.json) as a typed message. Every rig's events go to
# one topic; `rig` says whose. docs/ros2.md describes the topics.

uint8 STATUS_FINAL=0
uint8 STATUS_TENTATIVE=1
uint8 STATUS_RETRACTED=2

std_msgs/Header header          # stamp: the service's wall clock just before publication; frame_id: empty
string rig                      # the rig's name, as in the Zenoh key vmci/<rig>/segments
uint64 run_id                   # segmenter run: a new value means the service restarted and sequence began at 0
uint64 epoch                    # segmenter restart counter: +1 after every end of stream
uint64 sequence                 # per rig and run, +1 for every event the service publishes
uint8 status                    # STATUS_FINAL, STATUS_TENTATIVE or STATUS_RETRACTED
uint64 sample_index             # segmentation-rate sample index of the change point
float64 time_s                  # stream time of the change point
uint64 segment_start_index      # the closed segment, from its start ...
float64 segment_start_s
uint64 segment_end_index        # ... to its exclusive end (= sample_index)
float64 segment_end_s
uint8 centre                    # winning speed-model centre (1, 2, 3 = 1/4, 1/2, 3/4; 0 for MCI)
float64 posterior
bool forced                     # nothing settled within the maximum segment length
float64 emitted_at_s            # stream time of the sample whose arrival decided the event
float64 detection_delay_s       # emitted_at_s - time_s
float64 sample_rate_hz          # segmentation rate the indices count
uint32 trigger_frame_number     # source frame whose arrival decided the event
float64 processing_latency_ms   # the triggering frame's arrival to just before publication
string label                    # name of the closed building block; empty without a gallery
float64 label_distance          # mm to the nearest example of that class; NaN without a gallery
string runner_up                # the next class; empty without a gallery
float64 runner_up_distance      # NaN without a gallery
