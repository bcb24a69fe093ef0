"""igtl."""
