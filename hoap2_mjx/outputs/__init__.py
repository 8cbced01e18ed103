"""Outputs: labelled signals (`signals_io`), the paper's figures (`plots`), survival maps
(`maps`), offscreen rendering and videos (`render`), the one JSON writer (`json_io`). Pure
host-side code on arrays and files; imports nothing of the package."""
