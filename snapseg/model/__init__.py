"""The SNAP neural mapper: image/aerial encoders, column lifting, modality fusion, matching head.

``NeuralMapper.build_map(tile, views, aerial)`` -> :class:`NeuralMap` (C x rows x cols in the tile grid);
``NeuralMapper.build_query(view)`` -> :class:`QueryBEV` (N points of the query frustum in the gravity
frame). ``load_mapper(run_dir)`` loads ``mapper.safetensors`` + ``mapper.json``.
"""

from .config import MapperConfig
from .mapper import NeuralMap, NeuralMapper, QueryBEV
from .query import query_grid

load_mapper = NeuralMapper.load

__all__ = ["MapperConfig", "NeuralMap", "NeuralMapper", "QueryBEV", "query_grid", "load_mapper"]
