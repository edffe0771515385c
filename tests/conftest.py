"""Test-wide settings: one BLAS/torch thread per process (see teacher_service.threads)."""

from teacher_service.threads import limit_threads

limit_threads(1)
