"""Old path of fgslam.frontend.track_log, kept while fgslam/backend/smart.py imports target_image_for from here."""
from fgslam.frontend.track_log import target_image_for as target_image_for
