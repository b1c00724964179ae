"""The jitted training program: one env batch stepped for a pack of runs (a single run is a pack of
one). :mod:`~mjx_vcf.program.program` holds ``Program`` (vector step -> round), :mod:`~mjx_vcf.program.group`
one run's learners and learning code, :mod:`~mjx_vcf.program.packing` which runs may share a program,
:mod:`~mjx_vcf.program.distributed` the device mesh, :mod:`~mjx_vcf.program.health` non-finite checks and
:mod:`~mjx_vcf.program.faults` the test-only fault plan."""
