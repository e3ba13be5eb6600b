"""Database layer: engine, ORM models (one file per table), migrations."""
