"""``python -m mjx_vcf ...`` is the ``mjx-vcf`` command (for hosts where the script is not on PATH)."""

from mjx_vcf.cli import main

if __name__ == "__main__":
    raise SystemExit(main())
