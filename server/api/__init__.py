"""The REST API (FastAPI, `/api/v1`) and the static web pages."""
