#!/bin/sh
# Container entry point: find the PIANO model file, then run the command (piano-serve, piano-pacs, ...).
# The file is mounted at $PIANO_MODEL (default /models/PIANO_RIGHT_dict.pkl); without it, the copy in the
# volume's cache ($XDG_CACHE_HOME/piano) is used, downloaded there once from the official repository
# (https://github.com/reyuwei/PIANO_model, sha256-checked) when PIANO_FETCH_MODEL=1. It is never part of the image.
set -e
if [ ! -f "${PIANO_MODEL:-}" ]; then
  cached="${XDG_CACHE_HOME:-$HOME/.cache}/piano/PIANO_RIGHT_dict.pkl"
  if [ ! -f "$cached" ] && [ "${PIANO_FETCH_MODEL:-0}" = "1" ]; then
    piano fetch-model --dest "$cached"
  fi
  if [ -f "$cached" ]; then
    export PIANO_MODEL="$cached"
  else
    echo "piano-serve: no PIANO model file at ${PIANO_MODEL:-(PIANO_MODEL unset)} or $cached." >&2
    echo "Mount the folder holding PIANO_RIGHT_dict.pkl at /models, or set PIANO_FETCH_MODEL=1 to download it" >&2
    echo "from https://github.com/reyuwei/PIANO_model into the volume (see its terms)." >&2
    exit 2
  fi
fi
exec "$@"
