"""The application layer's modules: the demo and its report, the layout and validate commands."""
