"""Registration pipelines: pure functions over SimpleITK images and numpy arrays."""
