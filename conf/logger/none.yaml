# No logger (tests, quick checks).
