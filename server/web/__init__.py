"""Server-rendered web pages for hazard managers and operators: sign-in, status, map, series, alerts, stations."""
