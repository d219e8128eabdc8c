"""GTSAM factor helpers, one module per sensor."""
