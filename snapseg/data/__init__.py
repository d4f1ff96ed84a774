"""The dataset format (records, captures, tensors, classes, point files) and the stages' output contracts."""
