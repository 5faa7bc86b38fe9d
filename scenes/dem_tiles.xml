<?xml version="1.0" encoding="utf-8"?>
<!-- terrain.xml's scene with the DEM read from its 2 x 2 GeoTIFF tiles (jacksboro_tile_*.tif,
     as a survey ships them: WGS 84 longitudes and latitudes, int16 metres, each tile
     starting one pixel after its neighbour) as one field: the filename pattern and
     georeference lay the tiles on one grid by their georeferencing (mi_heightfield.mosaic),
     without the crack one cell wide that the tiles would leave as fields of their own.

     Units: georeference puts the ground in metres (degrees measured with the lengths of a
     degree at the raster's centre), x = east, y = north, centred on the raster's centre;
     to_world, applied after it, makes them kilometres as in terrain.xml. Heights: z = scale
     * h with h in metres, scale = 3, a VERTICAL EXAGGERATION OF 3, then kilometres too. -->
<scene version="3.0.0">
    <default name="spp" value="64"/>
    <default name="resx" value="640"/>
    <default name="resy" value="480"/>

    <integrator type="hf_path">
        <integer name="max_depth" value="6"/>
    </integrator>

    <sensor type="perspective">
        <float name="fov" value="30"/>
        <string name="fov_axis" value="x"/>
        <float name="near_clip" value="0.01"/>
        <float name="far_clip" value="1000"/>
        <transform name="to_world">
            <lookat origin="11, -13, 14" target="0, 0, 1" up="0, 0, 1"/>
        </transform>
        <sampler type="independent">
            <integer name="sample_count" value="$spp"/>
        </sampler>
        <film type="hdrfilm">
            <integer name="width" value="$resx"/>
            <integer name="height" value="$resy"/>
            <rfilter type="gaussian"/>
        </film>
    </sensor>

    <!-- Afternoon sun from the south-west, 30 degrees above the horizon
         (sun_direction points towards the sun; z is up in the sunsky emitter). -->
    <emitter type="sunsky">
        <vector name="sun_direction" x="-0.6124" y="-0.6124" z="0.5"/>
        <float name="turbidity" value="3"/>
        <rgb name="albedo" value="0.2"/>
        <!-- Exposure: sun and sky scaled alike (+1.3 stops), so the 8-bit image is neither
             dark nor clipped. -->
        <float name="sun_scale" value="2.5"/>
        <float name="sky_scale" value="2.5"/>
    </emitter>

    <shape type="heightfield">
        <string name="filename" value="jacksboro_tile_*.tif"/>
        <boolean name="georeference" value="true"/>
        <float name="scale" value="3"/>
        <transform name="to_world">
            <scale value="0.001"/>
        </transform>
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0.32, 0.33, 0.22"/>
        </bsdf>
    </shape>
</scene>
