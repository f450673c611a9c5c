"""The control-centre server: ingest, pairing, database, processing, alerts, REST API."""
