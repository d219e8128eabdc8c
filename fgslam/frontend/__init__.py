"""Visual front-end: camera model, features, tracking, keyframes, PnP, triangulation."""
