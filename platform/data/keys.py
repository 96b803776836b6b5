"""Key names of the Sample contract: one dict per training window (docs/architecture.md, "Contracts").

Images are uint8 HWC numpy arrays. Every reader yields exactly these keys.
"""

RGB_STATIC = "rgb_static"  # (H, W, 3) uint8, current static-camera frame
RGB_GRIPPER = "rgb_gripper"  # (h, w, 3) uint8, current wrist-camera frame
ROBOT_OBS = "robot_obs"  # (15,) float32 proprio in CALVIN's layout
ACTIONS = "actions"  # (T, 7) float32 relative actions of frames t .. t+T-1
GOAL_RGB_STATIC = "goal_rgb_static"  # (H, W, 3) uint8, future frame picked by the goal sampler
LANG_TEXT = "lang_text"  # str instruction; "" when the window is unlabelled
HAS_LANG = "has_lang"  # bool, True when LANG_TEXT holds a real instruction
FUTURE_RGB_STATIC = "future_rgb_static"  # (H, W, 3) uint8, frame t+v for MGF
FUTURE_RGB_GRIPPER = "future_rgb_gripper"  # (h, w, 3) uint8, frame t+v for MGF
FRAME_ID = "frame_id"  # int, dataset frame id of the current frame

ALL = (
    RGB_STATIC,
    RGB_GRIPPER,
    ROBOT_OBS,
    ACTIONS,
    GOAL_RGB_STATIC,
    LANG_TEXT,
    HAS_LANG,
    FUTURE_RGB_STATIC,
    FUTURE_RGB_GRIPPER,
    FRAME_ID,
)

# Optional keys (not every reader or batch has them; not in ALL):
GOAL_FRAME_ID = "goal_frame_id"  # (B,) int64, frame id of GOAL_RGB_STATIC (frozen goal caches)
# frozen-encoder outputs read from per-frame caches (platform/data/frozen_cache.py), float16
GOAL_EMBEDDING = "goal_embedding"  # (B, ...) of the goal frame's static image
RGB_STATIC_EMBEDDING = "rgb_static_embedding"  # (B, ...) of RGB_STATIC
RGB_GRIPPER_EMBEDDING = "rgb_gripper_embedding"  # (B, ...) of RGB_GRIPPER
