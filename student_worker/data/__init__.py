"""Data shipped with the student worker: the Stump Tracks test sets (``test_sets.json``).

A package (not a plain folder) so that ``importlib.resources`` finds the files and the
``*.json`` package-data rule installs them.
"""

__all__: list[str] = []
