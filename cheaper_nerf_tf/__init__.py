"""Cheaper-NeRF and vanilla NeRF in TensorFlow 2 / Keras 3.

The pipeline, one module per stage:
scene files -> datasets -> rays -> sampling -> encoding -> model -> render -> metrics -> train_lib
"""

__version__ = "0.1.0"
