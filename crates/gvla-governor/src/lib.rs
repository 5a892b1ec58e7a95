//! The governor r_phi (3-layer MLP on the base policy terminal embedding), its labels, calibration and the anomaly-detector baselines.
