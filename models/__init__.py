"""The robot and vehicle models (SDF, mesh, textures), shipped as package data; geometry.py
holds the dimensions the scene shares with the generator, make_models.py writes the files."""

from pathlib import Path

MODELS_DIR = Path(__file__).resolve().parent
