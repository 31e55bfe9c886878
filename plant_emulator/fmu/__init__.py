"""Plants as FMI 2.0 co-simulation FMUs: the rig's kilns exported, any plant FMU imported.

Not pure (an FMU is a shared library and files): this package sits above
``hil.analysis`` and below the daemons.  Nothing here is imported until an FMU is
used, so the daemons and ``hil simulate`` without one never load fmpy or pythonfmu.
"""
