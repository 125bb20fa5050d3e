"""Browser tests of the pages in ``frontend/`` (Playwright driving Debian's chromium)."""
