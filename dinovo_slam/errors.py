"""Exception types of the spine. Each names the file or key that caused it."""


class DinovoError(Exception):
    """Base class of every error this package raises on purpose."""


class ConfigError(DinovoError):
    """A configuration key is unknown, of the wrong type or out of range."""


class DatasetError(DinovoError):
    """Input data is missing, unreadable or inconsistent."""


class TrajectoryError(DinovoError):
    """A trajectory file cannot be parsed or does not match its partner."""


class WeightsError(DinovoError):
    """Model weights are missing, foreign, truncated or do not fit the architecture."""


class EstimateError(DinovoError):
    """An estimate (frontend pose, patch depth, backend pose or point) is NaN or infinite; names the frame."""
