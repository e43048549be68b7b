"""S104: an undeclared observation key."""

FAULT = "unexpected_key"
