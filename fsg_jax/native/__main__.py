"""`python -m fsg_jax.native`: build the native kernels if needed and say where they are (or why not)."""

import sys

from fsg_jax import native


def main() -> None:
    if native.enabled_by_env():
        try:
            native.build_library()
        except RuntimeError as e:
            print(f"native kernels not built: {e}", file=sys.stderr)
    print(("native kernels: " if native.available() else "native kernels unavailable: ") + native.status())


if __name__ == "__main__":  # importing this module (pkgutil.walk_packages) builds nothing
    main()
