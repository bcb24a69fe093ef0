"""wiimote."""
