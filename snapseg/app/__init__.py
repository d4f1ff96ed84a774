"""The application layer, on top of the core and the stages: the `snapseg` command line (cli), the Python
API (api), the demo and its report, the layout and validate commands."""
