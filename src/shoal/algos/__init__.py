"""The learners: one file per algorithm on the shared interface of :mod:`shoal.algos.base`."""
