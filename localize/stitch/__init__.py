"""Large-area maps (`snapseg map`, `snapseg localize --stitched`): the grid and its cell-wise max (grid),
its files (files), building one (build), localizing against one (localize) and the command line (cli)."""
