# Embodiment specs of the bundled smoke data (see README.md). Paths are relative to this file.
# Durations are seconds; the loader converts them to steps at each source's rate and records both.
embodiments:
  - name: robot
    # Bridge V1 (WidowX 250, real teleop), 25 episodes x 10 steps at 5 Hz, one real 64x64 camera view.
    source:
      format: npz
      path: bridge_widowx.npz
      frames_path: bridge_widowx_images.npz
      instruction_key: episode_language
    layout: {dim: 7, position: [0, 1, 2], rotation: [3, 4, 5], gripper: [6]}
    fps: 5.0
    camera_views: [image_0]
    chunk_s: 1.0            # 5 steps of [dx, dy, dz, droll, dpitch, dyaw, gripper]
    keyframe_stride_s: 1.0  # keyframes at steps 0 and 5 of each 10-step episode
    norm_stats: norm_stats/robot.json
  - name: human
    # MediaPipe right-hand keypoints from a real video (30 Hz), cut into 3 s segments; no camera frames.
    source:
      format: npz
      path: mediapipe_hand.npz
      action_keys: keypoints
      dims: [3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15, 16, 17, 18, 19, 20, 21, 22, 23, 24, 25, 26, 27, 28, 29, 30,
             31, 32, 33, 34, 35, 36, 37, 38, 39, 40, 41, 42, 43, 44, 45, 46, 47, 48, 49, 50, 51, 52, 53, 54, 55, 56,
             57, 58, 59, 60, 61, 62]  # keypoints 1-20 (x, y, z); keypoint 0, the wrist, is the frame's origin
    layout:
      dim: 60
      extra: {fingers: [0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15, 16, 17, 18, 19, 20, 21, 22, 23, 24, 25,
                        26, 27, 28, 29, 30, 31, 32, 33, 34, 35, 36, 37, 38, 39, 40, 41, 42, 43, 44, 45, 46, 47, 48,
                        49, 50, 51, 52, 53, 54, 55, 56, 57, 58, 59]}
    fps: 30.0
    camera_views: []
    chunk_s: 1.0            # 30 steps
    keyframe_stride_s: 1.0
    norm_stats: norm_stats/human.json
