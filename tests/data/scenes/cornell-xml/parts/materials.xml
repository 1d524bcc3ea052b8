<scene version="3.0.0">
    <!-- Shared materials, pulled in by scene.xml through <include>. -->
    <bsdf type="diffuse" id="white">
        <rgb name="reflectance" value="0.73, 0.71, 0.68"/>
    </bsdf>
    <bsdf type="diffuse" id="red">
        <rgb name="reflectance" value="0.63, 0.065, 0.05"/>
    </bsdf>
    <bsdf type="diffuse" id="green">
        <rgb name="reflectance" value="0.14, 0.45, 0.091"/>
    </bsdf>
    <bsdf type="dielectric" id="glass">
        <float name="int_ior" value="1.5"/>
    </bsdf>
</scene>
