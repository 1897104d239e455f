"""The hand in 3D: hand model, 2D keypoints, hand slots, depth, fusion, smoothing and the keypoints3d step."""
