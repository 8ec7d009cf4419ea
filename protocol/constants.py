"""Protocol-wide constants. Time values carry their unit; derived values are built from others."""

SCHEMA_VERSION = 1

NS_PER_MS = 1_000_000
NS_PER_S = 1_000_000_000

# Clock sync
CLOCK_BURST_COUNT = 96                       # exchanges in a full burst (start, restart): the young window's min-RTT pick
CLOCK_BURST_GAP_NS = 15 * NS_PER_MS          # pause between exchanges of a burst
CLOCK_RESYNC_PERIOD_NS = 5 * NS_PER_S        # a burst this often
CLOCK_QUERY_TIMEOUT_NS = 500 * NS_PER_MS     # an exchange not answered by then is lost
CLOCK_WINDOW_SAMPLES = 192                   # samples the estimator keeps
CLOCK_BEST_FRACTION = 0.3                    # share of the window (smallest round trips) it fits
CLOCK_STEP_THRESHOLD_NS = 50 * NS_PER_MS     # an offset jump this large is a clock step: restart the estimate
CLOCK_MIN_DRIFT_SPAN_NS = 10 * NS_PER_S      # fit a drift only over samples spanning this long (shorter: weighted mean)

CLOCK_WATCH_PERIOD_NS = 200 * NS_PER_MS      # a camera compares its wall clock with its monotonic clock this often
CLOCK_WATCH_BRACKET_NS = 500_000             # a comparison whose monotonic readings are further apart is retried

# Trigger
TRIGGER_ALLOWANCE_NS = 100 * NS_PER_MS       # the paper's allowance
TRIGGER_UNCERTAINTY_SIGMAS = 3.0             # added on top of the largest one-way delay
TRIGGER_RETRANSMIT_NS = 200 * NS_PER_MS      # one TCP retransmission (Linux's minimum RTO; sim.network's RETRANSMIT_NS)
FRAME_DEADLINE_NS = 8 * NS_PER_S             # frames arriving after capture_at + this are late
CAMERA_RESEND_PERIOD_NS = 1 * NS_PER_S       # an un-acknowledged frame is sent again this often
RESUME_GRACE_NS = 6 * NS_PER_S               # a shot left capturing by a host restart waits at least this for its frames

# Presence
LIVELINESS_SETTLE_NS = 300 * NS_PER_MS       # time to let liveliness tokens propagate

# Sizes
MAX_ID_LEN = 64
MAX_MESSAGE_BYTES = 2 * 1024 * 1024          # default cap for control messages
MAX_FRAME_BYTES = 24 * 1024 * 1024           # a JPEG of a 12 MP phone photo fits
MAX_GEOMETRY_BYTES = 64 * 1024 * 1024
MAX_TEXTURE_BYTES = 48 * 1024 * 1024
MAX_DEPTH_BYTES = 48 * 1024 * 1024            # one camera's depth: a 16-bit and an 8-bit PNG of its frame
MAX_IMAGE_SIDE_PX = 8192

# Clips (--capture clip, docs/clips.md)
CLIP_BEFORE_S = 1.0                          # default window before the trigger
CLIP_AFTER_S = 1.0                           # default window after it
MAX_CLIP_WINDOW_NS = 10 * NS_PER_S           # before + after at most this long
MAX_CLIP_FRAMES = 1200                       # frames in one clip (10 s at 120 fps)
MAX_CLIP_CHUNK_BYTES = 8 * 1024 * 1024       # one clip_chunk message (a few 800x600 JPEGs)
MAX_CLIP_CHUNKS = 1024
CLIP_SLACK_NS = 50 * NS_PER_MS               # a frame this far outside the window (its period, the clock's error) is kept
