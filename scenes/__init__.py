"""The project's scenes, installed with the package as patchcl.scenes (Newell's tea set: JSON
scenes and their .bpt patch files); scenes/extreme/ stays in the source tree for the tests."""
