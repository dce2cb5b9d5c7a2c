"""Exporting a trained field: the density's level set as a coloured mesh."""
