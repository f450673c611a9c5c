"""The REST API (FastAPI): displacement, epochs, stations, series, alerts, health and metrics."""
