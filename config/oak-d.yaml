# Live OAK-D source (devices/oak.py): `any6d run --source oak:config/oak-d.yaml`.
# Every key is optional; a missing key takes the default shown here (the same as plain `--source oak`).

device: null            # MxID, IP address or USB port name; null = the first device found
width: 640              # colour size; depth is aligned to colour at this size (width: multiple of 16)
height: 480
fps: 30
mono_width: 640         # stereo pair (CAM_B/CAM_C) input size
mono_height: 400
depth_preset: DEFAULT   # StereoDepth preset: DEFAULT, FAST_ACCURACY, FAST_DENSITY, FACE, HIGH_DETAIL,
                        # ROBOTICS, DENSITY, ACCURACY
undistort: true         # undistort colour on the device (frames then carry no distortion)
fixed_focus: true       # hold the colour lens at the position it was calibrated at (alignment)

usb2: false             # force USB2 (480 Mbps) from the start, e.g. for a long or flaky cable
usb2_fallback: true     # on a repeated link fault, reconnect at USB2 for the rest of the session

imu: false              # attach accelerometer + gyroscope samples to Frame.extras["imu"]
imu_rate_hz: 200

queue_size: 4           # device output queue; the source always takes the newest, older ones are drops
startup_timeout_s: 10   # first synced frame must arrive within this
frame_timeout_s: 2      # no frame for this long counts as a lost link
reconnect_attempts: 5   # per link loss; then the source raises SourceError
reconnect_backoff_s: 0.5      # first wait, doubled after every failed attempt ...
reconnect_backoff_max_s: 8    # ... up to this
intrinsics_tolerance: 0.02    # warn when frame and calibration intrinsics differ by more (relative to fx)
