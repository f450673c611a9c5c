"""Simulated peers for tests, benches and demos: pty serial devices, SNTP, link cuts, receipts."""
