"""The MuJoCo agent of section 4: environment, scripted expert, demonstrations, the GATS agent,
its training recipe (``train``) and its closed-loop evaluation."""
