"""Fusion methods behind one interface (iSAM2, fixed-lag, replace-on-arrival, EKF)."""
