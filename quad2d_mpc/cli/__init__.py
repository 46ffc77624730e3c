"""Command-line tools: ``quad2d-plan``, ``quad2d-report``, ``quad2d-demo``."""
