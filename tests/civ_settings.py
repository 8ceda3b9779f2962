"""CIV settings for tests whose subject is not CIV itself: 3 trials of the 2 best detections
(6 extractions a frame, ~60 ms each here) instead of the paper's 5 of 5. CIV's own rules are
tested with the paper's settings in test_civ.py, and the env's in test_safe_start.py."""

FEW_TRIALS = {"trials": 3, "min_successes": 2, "max_detections": 2}
