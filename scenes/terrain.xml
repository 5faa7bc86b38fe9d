<?xml version="1.0" encoding="utf-8"?>
<!-- The Jacksboro fault DEM (matplotlib's sample data, real elevations in metres) under
     sun and sky, seen obliquely (37 degrees down) from above its south-east corner,
     framed so that the terrain fills the picture (past its edges the sky's lower
     hemisphere is black).

     Units: world units are kilometres, x = east, y = north, z = up. The field spans
     30.1 km (east-west) x 31.8 km (north-south), from terrain.jacksboro_extent(): the
     to_world half-extents are 15.0265 and 15.9057 km. The y half-extent is negative
     because sample row 0 of the DEM is its northern edge while the field puts row 0 at
     object y = -1: the mirror puts it at +y (north), so the map is not reversed, and
     flip_normals turns the normals, which the mirror points down, up again.
     Heights: z = scale * h with h in metres, scale = 0.001 km/m x 3, a VERTICAL
     EXAGGERATION OF 3 (the real relief, 236..1076 m, would look almost flat at 30 km). -->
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
        <string name="filename" value="jacksboro.exr"/>
        <float name="scale" value="0.003"/>
        <boolean name="flip_normals" value="true"/>
        <transform name="to_world">
            <scale x="15.0265" y="-15.9057" z="1"/>
        </transform>
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0.32, 0.33, 0.22"/>
        </bsdf>
    </shape>
</scene>
