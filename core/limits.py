"""Documented bounds on what spn-viz accepts from a file or a command line.

Everything a user hands in (a scene log, a real log, a pickle, a checkpoint) is checked
against these before anything of that size is allocated, so a small hostile file cannot
exhaust memory or time. Each is far above what any real scene or shipped model needs.
"""

from __future__ import annotations

# --- scenes ---------------------------------------------------------------------------------
MAX_FRAMES = 6_000
"""Frames in one scene: 10 minutes at 10 Hz (real logs are 10-25 s)."""
MAX_AGENTS = 2_000
"""Tracked objects in one scene besides the SDV (a dense real scene has a few hundred)."""
MAX_AGENT_FRAMES = 2_000_000
"""Agents x frames in one scene (about 100 MB of track arrays)."""
MAX_MAP_POINTS = 2_000_000
"""Map polyline points in one scene."""
MAX_MAP_POLYLINES = 200_000
"""Map polylines (and static obstacles, and successor pairs) in one scene."""
MAX_COORD_M = 1e7
"""|x|, |y| of any position, metres (UTM northings are below 1e7)."""
MAX_SIZE_M = 50.0
"""Length and width of any box, metres."""
MAX_SPEED_MS = 150.0
"""|velocity| of any track, m/s."""
MAX_YAW_RAD = 1e3
"""|yaw| of any pose, radians (yaws are wrapped; this only rejects garbage)."""
DT_RANGE_S = (0.01, 1.0)
"""Seconds between frames."""
ID_PATTERN = r"[A-Za-z0-9][A-Za-z0-9._-]{0,127}"
"""A scene id: it names output files, so only these characters, and no leading dot."""

# --- files ----------------------------------------------------------------------------------
MAX_SCENE_LOG_DECOMPRESSED = 64 * 2**20
"""Bytes an MCAP scene log may decompress to, all chunks together (a 25 s scene with 80
agents is about 2 MB; this bound keeps the parsed JSON well under 1 GB)."""
MAX_SCENE_LOG_BYTES = 256 * 2**20
"""Size of an MCAP scene log file."""
MAX_PICKLE_BYTES = 256 * 2**20
"""Size of a ScenarioNet pickle file."""
MAX_PICKLE_ELEMENTS = 10_000_000
"""Elements reachable in an unpickled object (container items and array elements, a shared
object counted each time it is reached): bounds "billion laughs" pickles."""
MAX_PICKLE_OPS = 2_000_000
"""Opcodes in a pickle, read before it is unpickled (a 2 MB nuScenes scenario has 58,000;
arrays are one opcode each)."""
MAX_PICKLE_DEPTH = 100
"""How deeply containers may nest in a pickle (a ScenarioNet scenario nests about 5)."""
MAX_REAL_FILE_BYTES = 256 * 2**20
"""Size of one file of a real log (parquet, feather, JSON map) and of one whole zarr array
(a scene's sample, not a whole data set: split those with l5kit first)."""
MAX_JSON_BYTES = 256 * 2**20
"""Size of a JSON file spn-viz reads: an eval JSON (100 scenes x 3 policies is about 1 MB),
a study result, a training record."""
MAX_CHECKPOINT_BYTES = 4 * 2**30
"""Size of a checkpoint (MAX_PARAMETERS float32 weights with their Adam state)."""
MAX_REAL_ROWS = 5_000_000
"""Rows of one table of a real log (an AV2 scenario has about 5,000; a sensor log's
annotations about 50,000)."""
MAX_REAL_DECODED_BYTES = 1 * 2**30
"""Bytes one table of a real log decodes to (checked from its metadata before decoding)."""
MAX_LANE_POINTS = 5_000
"""Points of one lane centreline derived from its boundaries (1 m apart: 5 km)."""

# --- models ---------------------------------------------------------------------------------
MAX_MODEL_WIDTH = 4_096
"""point_dim, d_model, ffn and head_hidden of a model config."""
MAX_MODEL_LAYERS = 32
"""point_layers, enc_layers and dec_layers of a model config."""
MAX_MODEL_HEADS = 64
MAX_MODEL_OUTPUTS = 64
"""num_plans and num_modes of a model config."""
MAX_PARAMETERS = 200_000_000
"""Parameters of a model (the paper's is 5.7 M)."""

# --- commands -------------------------------------------------------------------------------
MAX_EVAL_SCENES = 1_000_000
"""Scenes in one `spn-viz eval`."""
MAX_TRAIN_SCENES = 20_000
"""Scenes in one `spn-viz train --scenes` / `--dagger-scenes` or a study's ranges (samples
are built in memory: about 1 MB a scene)."""
MAX_GENERATE_SCENES = 100_000
"""Scene logs one `spn-viz scenes generate` writes (about 100 KB each)."""
MAX_JOBS = 64
"""Worker processes of one `spn-viz eval --jobs`."""

# --- serving --------------------------------------------------------------------------------
HOST_RESOLVE_TIMEOUT_S = 3.0
"""How long `--host NAME` may take to resolve before it is refused."""
