"""The smoother core (:class:`~fgslam.backend.smoother.core.Smoother`) and its parts: state records, the
published output, the alignment at the start, recovery from failed updates, the fixed-lag window."""
