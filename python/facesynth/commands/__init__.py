"""One module per command-line verb; see :mod:`facesynth.cli`."""
