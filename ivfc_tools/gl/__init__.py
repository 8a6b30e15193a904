"""Headless OpenGL (EGL / OSMesa) and the pyrender scene renderer shared by render's GL backends and synth."""
