"""The demo `make demo` runs (grows with each issue)."""
