"""Alerts: rule evaluation, the pure notification decision, the e-mail outbox."""
