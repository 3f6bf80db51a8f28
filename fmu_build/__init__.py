"""The FMU builder: the control law of controller/ and the kinematic plant of plant_fmu/ as FMI 2.0
and 3.0 co-simulation FMUs (CasADi code generation, modelDescription.xml, gcc, zip, fmpy validation).

    python -m fmu_build [options]    # the same as `python build.py` in a checkout, or `grapple build`
"""
