"""The application layer: the runnable processes (the ``bilivla`` CLI, the edge composition, demo,
console, status, recorder and certificate commands) and their wiring. It may import every part;
only ``bench/`` and ``tests/`` import it."""
