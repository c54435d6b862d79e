"""Running the system: `up` and `demo` (their child processes), `secure`, `explain`."""
