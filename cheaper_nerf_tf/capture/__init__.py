"""Camera poses for your own photos (structure from motion with pycolmap)."""
