"""Files in and out: volumes (NIfTI, and DICOM series through :mod:`piano.io.dicom`), meshes (GLB, OBJ,
STL), label volumes and their table, DICOM SEG and SR, Slicer's ``.seg.nrrd``.

- :mod:`piano.io.volume`: :class:`Volume`, a 3D array and its affine (world RAS mm), NIfTI in and out;
- :mod:`piano.io.dicom`: DICOM MR series (files, zips) read into a :class:`Volume`;
- :mod:`piano.io.mesh`: bone meshes as GLB (metres, as glTF says), OBJ and STL (mm);
- :mod:`piano.io.labels` and :mod:`piano.io.label_table`: bone label volumes (value = bone id + 1) and
  their names, colours and codes;
- :mod:`piano.io.dicom_seg`, :mod:`piano.io.dicom_sr`, :mod:`piano.io.seg_nrrd`: the label volume and the
  joints as DICOM Segmentation and Structured Report, and as a 3D Slicer segmentation.
"""

from piano.io.volume import Volume

__all__ = ["Volume"]
