"""Many-tile rasterization (tiles mode): the tile lists (tiles_list, tiles_along) and the streaming path that
bins point files in chunks into thousands of tiles with bounded memory (plan, index, runner, merge, writer,
chained by pipeline.rasterize_tiles under a StreamConfig)."""
