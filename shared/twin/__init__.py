"""The digital twin: synthetic two-camera stations over a moving slope, with exact truth."""
