"""Students: the toy grid student, the Stump Tracks walker and the SAC learner."""

__all__: list[str] = []
