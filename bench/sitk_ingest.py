#!/usr/bin/env python3
"""SimpleITK baseline for `portplan ingest`: ImageSeriesReader + writing the same .nii.gz.

Usage: python3 bench/sitk_ingest.py DICOM_DIR OUT.nii.gz
Prints the wall time in seconds. Peak memory is measured by the caller (/usr/bin/time -v).
"""
import sys
import time

import SimpleITK as sitk

t0 = time.perf_counter()
reader = sitk.ImageSeriesReader()
names = reader.GetGDCMSeriesFileNames(sys.argv[1])
reader.SetFileNames(names)
image = reader.Execute()
image = sitk.Cast(image, sitk.sitkInt16)
sitk.WriteImage(image, sys.argv[2], useCompression=True)
print(f"{time.perf_counter() - t0:.3f}")
