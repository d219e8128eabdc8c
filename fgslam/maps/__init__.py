"""Several maps, one map: place recognition across maps (:mod:`~fgslam.maps.index`), geometric verification
(:mod:`~fgslam.maps.verify`) and the merge with a joint bundle adjustment (:mod:`~fgslam.maps.merge`)."""
