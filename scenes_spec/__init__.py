"""The wire contract of exolab: conventions, Zenoh key expressions, MCAP topics, schemas.

Everything another program (the Unity VR app, a force-plate bridge, a second recorder)
must agree on lives here, and nothing here imports the rest of exolab.
"""
