"""Data shipped with the student worker: the Stump Tracks test sets (``test_sets.json``).

A package (not a plain folder) so that ``importlib.resources`` finds the files and the
``*.json`` package-data rule installs them.
"""

__all__ = ["DEFAULT_TEST_SET", "TEST_SET_NAMES"]

# The names live here, with the file that holds the sets, rather than in
# ``student_worker.test_sets``: that module imports gymnasium, and the specs that name a
# test set (``orchestration.spec``, ``student_worker.learners``) must stay cheap to import.
DEFAULT_TEST_SET = "uniform-50"
"""The test set a walker is scored on unless the experiment names another."""
TEST_SET_NAMES = ("uniform-50", "grid-100", "low-stumps-25")
