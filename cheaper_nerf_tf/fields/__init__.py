"""What the renderer queries, behind one contract (fields/nerf.py): encodings, the NeRF
field, the hash-grid field."""
