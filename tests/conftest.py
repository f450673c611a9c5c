"""Project-wide test settings (shared test helpers live in tests/support/, import them as tests.support.X)."""
