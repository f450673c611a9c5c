"""Ingest: take complete uploads from the station inboxes, check, archive, record and acknowledge them."""
