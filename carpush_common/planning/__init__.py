"""Planning: the object's path among obstacles, the stable-pushing mechanics, contacts and forces."""
