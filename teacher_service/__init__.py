"""The teacher side of ``classroom``.

``teacher_service.teachers`` holds the pure curriculum algorithms (ALP-GMM, IN, AGAIN,
Random, Oracle); the rest of the package is the long-running gRPC server that keeps one
teacher per student.
"""

__all__: list[str] = []
