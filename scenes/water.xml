<?xml version="1.0" encoding="utf-8"?>
<!-- Shallow sea: a wavy water surface (dielectric, IOR 1.33) over a sandy sea floor, both
     height fields, under a sunsky sky (its sun disc off, see the emitter); the camera
     stands 4 m above the water looking obliquely across it, so the sea floor shows
     through the near water (refraction) and the sky is mirrored in the far water
     (reflection, Fresnel grows towards grazing).

     Units: metres, z up, mean sea level z = 0. Both fields cover the same 64 m x 64 m
     patch (to_world half-extent 32 m) and keep their heights in metres (scale 1):
     waves.exr, Phillips-spectrum waves for a 4 m/s wind along +x (significant wave
     height 0.34 m), and seafloor.exr, -1.5 m deep at the camera's end (y = -32 m)
     sloping to -6 m, with sand ripples and dunes, coloured by seafloor_color.png (see
     make_inputs.py). The frame is filled with water, so no ray leaves the patch over
     the (black) lower hemisphere of the sky. -->
<scene version="3.0.0">
    <default name="spp" value="64"/>
    <default name="resx" value="640"/>
    <default name="resy" value="480"/>

    <integrator type="hf_path">
        <integer name="max_depth" value="8"/>
        <integer name="rr_depth" value="6"/>
    </integrator>

    <sensor type="perspective">
        <float name="fov" value="50"/>
        <string name="fov_axis" value="x"/>
        <float name="near_clip" value="0.01"/>
        <float name="far_clip" value="1000"/>
        <transform name="to_world">
            <lookat origin="0, -26, 4" target="0, -12, -2.5" up="0, 0, 1"/>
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

    <!-- Skylight of a sun behind the camera (from the south-south-east, 25 degrees high),
         the sun disc itself switched off (sun_scale 0): sunlight reaches the sea floor only
         through the specular water surface (caustics), which a unidirectional path tracer
         finds only when a diffuse bounce happens to point at the 0.5-degree disc, i.e. as
         fireflies; and shadow rays towards it are blocked by the water. The sky, brighter
         towards the sun, lights the floor smoothly. sky_scale 6 is the exposure. -->
    <emitter type="sunsky">
        <vector name="sun_direction" x="0.30" y="-0.86" z="0.42"/>
        <float name="turbidity" value="4"/>
        <float name="sun_scale" value="0"/>
        <float name="sky_scale" value="6"/>
    </emitter>

    <!-- Water surface (its id names it in mi.traverse keys, e.g. water.data, and to the
         frames command). -->
    <shape type="heightfield" id="water">
        <string name="filename" value="waves.exr"/>
        <float name="scale" value="1"/>
        <transform name="to_world">
            <scale x="32" y="32" z="1"/>
        </transform>
        <bsdf type="dielectric">
            <float name="int_ior" value="1.33"/>
            <float name="ext_ior" value="1.000277"/>
        </bsdf>
    </shape>

    <!-- Sea floor, below the lowest wave trough everywhere. -->
    <shape type="heightfield" id="seafloor">
        <string name="filename" value="seafloor.exr"/>
        <float name="scale" value="1"/>
        <transform name="to_world">
            <scale x="32" y="32" z="1"/>
        </transform>
        <!-- Sand colours of the same grid (seafloor_color.png, pixel (r, c) = sample (r, c));
             to_uv maps the field's uv = (c, r) / 256 onto the pixel centres (c + 0.5, r + 0.5)
             / 257, so the bilinear lookup returns each sample's own pixel. -->
        <bsdf type="diffuse">
            <texture type="bitmap" name="reflectance">
                <string name="filename" value="seafloor_color.png"/>
                <string name="wrap_mode" value="clamp"/>
                <transform name="to_uv">
                    <scale x="0.99610895" y="0.99610895"/>
                    <translate x="0.00194553" y="0.00194553"/>
                </transform>
            </texture>
        </bsdf>
    </shape>
</scene>
