"""The web viewer: ``fastev view RUN`` and ``fastev train ... --viewer`` (the optional extra ``viewer``)."""
