"""The MuJoCo agent of section 4: environment, scripted expert, demonstrations and the GATS agent."""
