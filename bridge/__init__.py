"""Bridge: message schemas, Zenoh sessions, link emulator, recorder, replay, launcher and CLI."""
