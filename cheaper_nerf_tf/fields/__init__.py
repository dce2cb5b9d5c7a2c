"""What the renderer queries, behind one contract (base.py: Field): pooling.py
(Cheaper-NeRF's pooled points), encodings, the NeRF field, the hash-grid field."""
