"""The interactive viewer: a run served to a browser with viser (make view, or live
beside training with --viewer)."""
