"""stub"""
def is_knob(env, name): return False
