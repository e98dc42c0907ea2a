"""tuner: optimization-based tuning of fixed-order controllers for the
flexible-manipulator benchmark of Moberg, Öhr and Gunnarsson."""

__version__ = "0.1.0"
