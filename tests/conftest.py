"""Suite-wide test setup."""

# CPython 3.11.7 can raise "SystemError: AST constructor recursion depth
# mismatch" when hypothesis's pytest plugin first imports hypothesis at the
# terminal summary while bus threads of earlier tests are still winding down.
# Importing it here, before any test starts a thread, keeps that off the table.
import hypothesis  # noqa: F401
