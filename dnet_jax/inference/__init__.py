"""Inference: the jitted predictor, video in metres, the exported artefact."""
