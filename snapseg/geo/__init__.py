"""Pure math and conventions: poses and frames, cameras, tiles, georeferencing."""
