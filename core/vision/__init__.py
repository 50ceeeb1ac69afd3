"""Camera state observation (paper section IV): four-quadrant markers from pixels to theta(s).

markers   the marker design (colours, quadrant order, angle rule) and the printable sheet
render    the simulated camera's renderer (rod frame -> pixels, with noise, blur, twist...)
detect    marker centres: contour (chroma threshold) or the paper's circular Hough, ROI tracking
orient    each marker's rotation from its four colour-segment centroids
calibrate pixel <-> rod-frame maps: from the camera model or from an image of the hanging arm
estimator MarkerEstimator: a Frame -> StateEstimate
overlay   detections drawn on the frame (paper Fig. 5)

Two cameras (issue 38; docs/markers.md, "Two cameras"):
stereo_camera     a calibrated pinhole (K, lens, pose) and the chessboard's geometry
render3d          one camera's view of the 3D rod, or of a chessboard, for the sim pair
stereo_calibrate  the pair from chessboard shots, and its refusals
stereo            StereoEstimator: markers triangulated, their tangents and confidences
"""
