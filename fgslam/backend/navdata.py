"""Old path of fgslam.backend.dead_reckoning, kept while fgslam/viz/rerun_view.py imports integrate_navdata here."""
from fgslam.backend.dead_reckoning import integrate_navdata as integrate_navdata
