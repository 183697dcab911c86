"""clothsim layer."""
